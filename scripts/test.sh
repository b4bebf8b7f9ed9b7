#!/usr/bin/env bash
# Set up a virtual environment (if needed) and run the test suite. This is the README's test command.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
# PyTorch's CUDA build, which pip takes on Linux x86_64, needs about 6,000 MB: say so before pip
# stops half-way with "No space left on device" (a CI machine once had too little).
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    free_mb=$(df -Pm . | awk 'NR==2 {print $4}')
    if [ "$free_mb" -lt 7000 ]; then
        echo "warning: $free_mb MB free on the disk of $(pwd); installing PyTorch may need about 6,000 MB" >&2
    fi
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -e ".[dev]"
.venv/bin/ruff check .
# pytest exits 5 when it collects no tests; that is a failure here too.
.venv/bin/python -m pytest -q "$@"
