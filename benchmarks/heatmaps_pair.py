"""The heatmaps stage of this checkout beside another commit's, on a cut of fly_pair_3000.

A change to the heatmaps path (or to the crops both training and inference cut) is judged by
two questions this script answers side by side on the same machine minutes: are the outputs
the same, and how much faster is it. For each checkout (this one, and ``--pair-with DIR``, a
checkout of the other commit) it writes a one-video project of the first ``--frames`` frames
of ``fly_pair_3000.mp4`` (:mod:`benchmarks.shared_data`) with its own work folder, runs
``segment`` and ``discover`` (``steps: 20``; a forward pass costs the same whatever the
weights) with that checkout's code, then runs ``bkind run --stage heatmaps --force``
``--repeats`` times, alternating the two checkouts, and reads each run's frames per second
from its manifest. It then says whether the two ``model.pt`` files are identical tensor for
tensor and the two heatmaps tables identical.

    nice -n 5 .venv/bin/python benchmarks/heatmaps_pair.py --pair-with /tmp/old-checkout
        [--frames 300 --repeats 3 --work runs/heatmaps_pair]

Each command runs in a subprocess whose working folder is the checkout, so Python imports
that checkout's packages (a script's own folder, or the working folder with ``-m``, comes
before the installed ones).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import cpu_name  # noqa: E402
from benchmarks.shared_data import flies  # noqa: E402
from pipeline.project_file import write_project_file  # noqa: E402

VIDEO = "fly_pair_3000"


def bkind(checkout: Path, *args: str) -> None:
    """``python -m bkind -q ARGS`` with ``checkout``'s code."""
    subprocess.run([sys.executable, "-m", "bkind", "-q", *args], cwd=checkout, check=True)


def commit(checkout: Path) -> str:
    """The short commit of ``checkout``."""
    out = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=checkout
    )
    return out.stdout.strip() or "?"


def prepare(checkout: Path, folder: Path, frames: int) -> Path:
    """A one-video project of the first ``frames`` frames, segmented and trained by ``checkout``."""
    doc = {
        "workdir": "work",
        "agents": 2,
        "device": "cpu",
        "videos": [
            {
                "id": VIDEO,
                "path": str(flies() / f"{VIDEO}.mp4"),
                "split": "train",
                "frames": [0, frames],
            }
        ],
        "stages": {"discover": {"steps": 20}},
    }
    project = write_project_file(folder / "project.yaml", doc)
    bkind(checkout, "run", str(project), "--until", "discover")
    return project


def same_outputs(a: Path, b: Path) -> tuple[bool, bool]:
    """Whether two projects' ``model.pt`` and heatmaps tables are identical."""
    import pyarrow.parquet as pq
    import torch

    ma, mb = (torch.load(p / "work/discover/model.pt", weights_only=True)["model"] for p in (a, b))
    model = ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma)
    ta, tb = (pq.read_table(p / f"work/heatmaps/{VIDEO}.parquet") for p in (a, b))
    return model, ta.equals(tb)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pair-with", type=Path, required=True, help="checkout of the other commit")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3, help="heatmaps runs of each checkout")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "heatmaps_pair")
    args = ap.parse_args(argv)
    checkouts = {"other": args.pair_with.resolve(), "this": ROOT}
    projects = {
        name: prepare(path, args.work.resolve() / name, args.frames)
        for name, path in checkouts.items()
    }
    rates: dict[str, list[float]] = {name: [] for name in checkouts}
    for _ in range(args.repeats):
        for name, path in checkouts.items():
            bkind(path, "run", str(projects[name]), "--stage", "heatmaps", "--force")
            manifest = projects[name].parent / f"work/heatmaps/{VIDEO}.manifest.json"
            rates[name].append(json.loads(manifest.read_text())["info"]["frames_per_second"])
    model, table = same_outputs(projects["other"].parent, projects["this"].parent)
    print(
        f"heatmaps, {VIDEO} first {args.frames} frames, {cpu_name()}, "
        f"{datetime.now():%Y-%m-%d %H:%M}; other = {commit(checkouts['other'])}, "
        f"this = {commit(ROOT)}; frames/s from each run's manifest, alternating\n"
    )
    print("| pair | other | this | this / other |\n|---|---:|---:|---:|")
    for i, (o, t) in enumerate(zip(rates["other"], rates["this"], strict=True), start=1):
        print(f"| {i} | {o:.2f} | {t:.2f} | {t / o:.2f} |")
    print(f"\nmodel.pt identical: {model}; heatmaps table identical: {table}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
