"""Write the benchmark projects of the two SLEAP fly videos (B-KinD-multi and B-KinD baseline).

    python benchmarks/configs/make_fly_configs.py [--data DIR]

For each video (``fly_pair_3000``: 3000 frames, 1024x1024, 2 flies, SLEAP analysis HDF5;
``centered_pair``: 1100 frames, 384x384, 2 flies, SLEAP ``.slp``) this runs exactly what a user
runs, ``bkind import sleap FILE --video VIDEO --out benchmarks/configs/<name> --test-fraction
0.2``: the two identity tracks become the ground truth (the ``.slp`` file's fragment tracks are
dropped) and the video becomes ``<name>_train`` (its first 80 % of frames) and ``<name>_test``
(the rest), frame ranges of the same file, because the keypoint regression is fitted on train
videos and scored on test videos. Two project files are written: ``project.yaml``
(B-KinD-multi, per-agent masking) and ``bkind.yaml`` (the single-agent B-KinD baseline,
``masking: none``), with the paper's Fly vs. Fly keypoint count and frame gap (K=10, gap 3), the
default (CPU-sized) input resolution, and a stated CPU budget of 600 steps (3 x 200). Then::

    python benchmarks/paper_protocol.py benchmarks/configs/fly_pair_3000/project.yaml --no-classify

runs both and prints their ``pct_mse/keypoints`` next to the mask-centroid baseline.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import os
import sys
from pathlib import Path

import yaml

from pipeline.formats.sleap import import_sleap
from pipeline.project_file import write_project_file
from pipeline.store import atomic_path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from shared_data import flies  # noqa: E402  (benchmarks/ is on sys.path above)

log = logging.getLogger("make_fly_configs")

HERE = Path(__file__).resolve().parent
DATASETS = {
    "fly_pair_3000": ("fly_pair_3000.analysis.h5", "fly_pair_3000.mp4"),
    "centered_pair": ("centered_pair_predictions.slp", "centered_pair_low_quality.mp4"),
}
TEST_FRACTION = 0.2
# K and frame gap as in the paper's Fly vs. Fly runs; 600 steps is the CPU budget of the
# issue-10 benchmark (add image_size: 256 and backbone: resnet50 for the paper's GPU setting).
FLY_DISCOVER = {"keypoints": 10, "frame_gap": 3, "epochs": 3, "steps_per_epoch": 200}


def make(name: str, data: Path) -> Path:
    """Write ``benchmarks/configs/<name>/`` (see the module docstring); return its folder."""
    src_name, video_name = DATASETS[name]
    out = HERE / name
    (out / "project.yaml").unlink(missing_ok=True)
    import_sleap(
        data / src_name,
        data / video_name,
        out,
        video_id=name,
        stages={"discover": dict(FLY_DISCOVER)},
        test_fraction=TEST_FRACTION,
    )
    text = (out / "project.yaml").read_text()
    header = [line.removeprefix("# ") for line in text.splitlines() if line.startswith("#")]
    doc = yaml.safe_load(text)
    # Paths relative to the project folder, so that a clone anywhere (with the data beside it,
    # or configs re-made with --data) runs them; the import wrote absolute ones.
    for video in doc["videos"]:
        video["path"] = os.path.relpath(video["path"], out)
    _relative_sources(out / "sources.csv")
    for variant, masking, path in (
        ("bkind-multi", "per_agent", out / "project.yaml"),
        ("bkind", "none", out / "bkind.yaml"),
    ):
        d = dict(doc, workdir=f"runs/{variant}")
        d["stages"] = {"discover": dict(FLY_DISCOVER, masking=masking)}
        write_project_file(
            path, d, [*header, f"Variant: {variant} (discover.masking = {masking})."]
        )
    return out


def _relative_sources(path: Path) -> None:
    """Rewrite the ``source`` column of ``sources.csv`` relative to its folder."""
    rows = list(csv.DictReader(path.read_text().splitlines()))
    for row in rows:
        row["source"] = os.path.relpath(row["source"], path.parent)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data",
        type=Path,
        default=flies(),
        help="default: $BKIND_SHARED_DATA/flies or ../shared/data/flies",
    )
    parser.add_argument("--only", choices=list(DATASETS), help="only this video")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from bkind.project import load_project

    for name in [args.only] if args.only else list(DATASETS):
        folder = make(name, args.data)
        for f in ("project.yaml", "bkind.yaml"):
            p = load_project(folder / f)
            print(f"{folder / f}: {len(p.videos)} videos, {p.agents} agents, workdir {p.workdir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
