"""The GPU benchmarks (``benchmarks/gpu_discover.py``, ``benchmarks/gpu_pipeline.py``) are one
command each for whoever has a GPU; their ``--cpu-smoke`` runs check, on any machine, that
they still run against the stages as they are now (issue 21)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("script", ["gpu_discover.py", "gpu_pipeline.py"])
def test_gpu_benchmark_cpu_smoke(script, tmp_path):
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), "--cpu-smoke"]
    if script == "gpu_pipeline.py":
        cmd += ["--out", str(tmp_path / "bench")]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    # The timing table of the training step: fp32 rows (per-agent masking in gpu_discover).
    row = "| per_agent | fp32 |" if script == "gpu_discover.py" else "| fp32 | fp32 |"
    assert row in done.stdout
