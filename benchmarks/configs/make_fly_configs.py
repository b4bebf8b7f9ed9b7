"""Write the benchmark projects of the two SLEAP fly videos (B-KinD-multi and B-KinD baseline).

    python benchmarks/configs/make_fly_configs.py [--data /work/shared/data/flies]

For each video (``fly_pair_3000``: 3000 frames, 1024x1024, 2 flies, SLEAP analysis HDF5;
``centered_pair``: 1100 frames, 384x384, 2 flies, SLEAP ``.slp``) this

1. reads the SLEAP keypoints as ``bkind import sleap`` does (the two identity tracks; the
   ``.slp`` file's fragment tracks are dropped),
2. cuts the video into a train clip (the first 80 % of the frames) and a test clip (the rest),
   because the keypoint regression is fitted on train videos and scored on test videos,
3. imports each clip with its slice of the keypoints (frames renumbered from 0) into
   ``benchmarks/configs/<name>/``, and writes two project files there: ``project.yaml``
   (B-KinD-multi, per-agent masking) and ``bkind.yaml`` (the single-agent B-KinD baseline,
   ``masking: none``), with the paper's Fly vs. Fly discovery settings (K=10, frame gap 3,
   256 px) and separate work directories.

The clips (``clips/``, re-encoded MP4) and the work directories are not committed; the
ground-truth tables and the YAML files are. Then::

    bkind run benchmarks/configs/fly_pair_3000/project.yaml
    bkind run benchmarks/configs/fly_pair_3000/bkind.yaml

and read ``regression_pct_mse``-type rows of ``runs/*/evaluate/metrics.parquet`` (or run
``python benchmarks/flies.py`` which does both and prints the table).
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import yaml

from pipeline.formats import Pose, import_pose
from pipeline.formats.sleap import read_sleap, select_tracks
from pipeline.store import atomic_path

log = logging.getLogger("make_fly_configs")

HERE = Path(__file__).resolve().parent
DATASETS = {
    "fly_pair_3000": ("fly_pair_3000.analysis.h5", "fly_pair_3000.mp4"),
    "centered_pair": ("centered_pair_predictions.slp", "centered_pair_low_quality.mp4"),
}
TRAIN_FRACTION = 0.8
FLY_DISCOVER = {"keypoints": 10, "frame_gap": 3, "image_size": 256}


def cut_clip(video: Path, start: int, stop: int, out: Path) -> Path:
    """Re-encode frames ``start <= i < stop`` of ``video`` into the MP4 ``out`` (atomically)."""
    import cv2

    from pipeline.video import iter_frames, probe

    info = probe(video)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        work = tmp.with_name(tmp.name + ".mp4")  # OpenCV needs the real suffix
        writer = cv2.VideoWriter(
            str(work), cv2.VideoWriter_fourcc(*"mp4v"), info.fps, (info.width, info.height)
        )
        try:
            for _, img in iter_frames(video, start, stop):
                writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        os.replace(work, tmp)
    return out


def make(name: str, data: Path) -> Path:
    """Write ``benchmarks/configs/<name>/`` (see the module docstring); return its folder."""
    from pipeline.video import probe

    src_name, video_name = DATASETS[name]
    src, video = data / src_name, data / video_name
    pose = select_tracks(read_sleap(src), None, str(src))
    n = min(probe(video).n_frames, pose.n_frames)
    cut = round(n * TRAIN_FRACTION)
    out = HERE / name
    (out / "project.yaml").unlink(missing_ok=True)
    for split, (a, b) in (("train", (0, cut)), ("test", (cut, n))):
        clip = cut_clip(video, a, b, out / "clips" / f"{name}_{split}.mp4")
        part = Pose(
            pose.xy[a:b],
            list(pose.keypoint_names),
            list(pose.agent_names),
            None,
            None if pose.scores is None else pose.scores[a:b],
        )
        import_pose(
            part,
            src,
            clip,
            out,
            f"{name}_{split}",
            split,
            {"discover": dict(FLY_DISCOVER)},
            "SLEAP",
        )
        log.info("%s %s: frames %d..%d of %s", name, split, a, b - 1, video.name)
    text = (out / "project.yaml").read_text()
    header = "".join(line + "\n" for line in text.splitlines() if line.startswith("#"))
    header += (
        f"# Frames 0..{cut - 1} of {video.name} are the train clip, {cut}..{n - 1} the test clip.\n"
    )
    doc = yaml.safe_load(text)
    for variant, masking, path in (
        ("bkind-multi", "per_agent", out / "project.yaml"),
        ("bkind", "none", out / "bkind.yaml"),
    ):
        d = dict(doc, workdir=f"runs/{variant}")
        d["stages"] = {"discover": dict(FLY_DISCOVER, masking=masking)}
        with atomic_path(path) as tmp:
            tmp.write_text(
                header
                + f"# Variant: {variant} (discover.masking = {masking}).\n"
                + yaml.safe_dump(d, sort_keys=False)
            )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("/work/shared/data/flies"))
    parser.add_argument("--only", choices=list(DATASETS), help="only this video")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from pipeline.config import load_project

    for name in [args.only] if args.only else list(DATASETS):
        folder = make(name, args.data)
        for f in ("project.yaml", "bkind.yaml"):
            p = load_project(folder / f)
            print(f"{folder / f}: {len(p.videos)} videos, {p.agents} agents, workdir {p.workdir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
