"""Assemble BENCHMARKS.md from the per-area result files in benchmarks/results/.

Each benchmark script's figures live in ``benchmarks/results/<area>.md`` (written with the
machine and the date of the run); this puts them together in pipeline order.
Run: ``.venv/bin/python benchmarks/collect.py``.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ORDER = [
    "demo",
    "real_flies",
    "real_flies_check",
    "fly_projects",
    "synth",
    "segment",
    "discover",
    "heatmaps",
    "classify",
    "formats",
    "scale",
]
HEADER = """# Benchmarks

Figures measured by the scripts in `benchmarks/`; each section names its script, machine and
date. Unless a section says otherwise the machine is the project's 2-core x86_64 build machine
without a GPU, often shared with other jobs (load average up to ~7), so absolute times are
pessimistic: compare ratios measured side by side in one run. No GPU was available to the
sessions that produced these figures; `benchmarks/gpu_discover.py` and
`benchmarks/gpu_pipeline.py` are ready for one.

"""


def main() -> None:
    results = ROOT / "benchmarks" / "results"
    names = [n for n in ORDER if (results / f"{n}.md").is_file()]
    names += sorted(p.stem for p in results.glob("*.md") if p.stem not in ORDER)
    parts = [HEADER]
    for name in names:
        text = (results / f"{name}.md").read_text().strip()
        parts.append(text.replace("../../docs/", "docs/").replace("../docs/", "docs/") + "\n")
    (ROOT / "BENCHMARKS.md").write_text("\n".join(parts))
    print(f"wrote BENCHMARKS.md from {len(names)} result files")


if __name__ == "__main__":
    main()
