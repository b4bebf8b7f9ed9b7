"""Heatmaps-stage throughput (frames/s) on CPU at several input sizes, and its peak memory on a
short and a long cut of the same video (memory must not grow with the video's length).

Usage::

    nice -n 10 .venv/bin/python benchmarks/heatmaps_throughput.py [--frames 3000 --short 300]
        [--sizes 128 256] [--out /tmp/heatmaps-bench] [--markdown benchmarks/results/heatmaps.md]

What it does: writes a synthetic two-mouse video (``evaluation.synth``) of ``--frames``
frames and a second video made of its first ``--short`` frames; runs the real ``segment``
stage and a few steps of the real ``discover`` stage per input size (the weights' values do not
change the cost of a forward pass); then runs the ``heatmaps`` stage on each video in a fresh
subprocess and reads that subprocess's peak resident memory (``ru_maxrss``). Frames per second
are the stage's own figure (model loading excluded), next to the decode-only rate of the same
video and masks.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.machine import cpu_name  # noqa: E402  (the repository is on sys.path above)

log = logging.getLogger("heatmaps_throughput")


def _stages() -> list:
    from stages.discover import STAGE as DISCOVER
    from stages.features import STAGE as FEATURES
    from stages.heatmaps import STAGE as HEATMAPS
    from stages.segment import STAGE as SEGMENT

    return [SEGMENT, DISCOVER, HEATMAPS, FEATURES]


def _child(project_path: str, video_id: str) -> None:
    """Run the heatmaps stage for one video in this (fresh) process; print a JSON line."""
    import torch

    from bkind.project import load_project
    from pipeline.config import stage_config
    from pipeline.masks import iter_masks
    from pipeline.stage import StageContext
    from pipeline.video import iter_frames

    stages = _stages()
    project = load_project(project_path, stages=stages)
    video = project.video(video_id)
    t0 = time.perf_counter()
    n = sum(
        1
        for _ in zip(
            iter_frames(video.path),
            iter_masks(project.workdir / "segment" / f"{video_id}.masks.parquet"),
            strict=True,
        )
    )
    decode_fps = n / (time.perf_counter() - t0)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # The stage functions are called directly, not through the runner: the benchmark measures
    # the stage's work, and must not trip over freshness while the code is being edited.
    by_name = {st.name: st for st in stages}

    def context(name: str) -> StageContext:
        st = by_name[name]
        return StageContext(project, st, stage_config(project, st), by_name, video, [video])

    ctx = context("heatmaps")
    t0 = time.perf_counter()
    ctx.stage.function()(ctx)
    wall = time.perf_counter() - t0
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    hwm = _vm_hwm_kb()
    info = ctx.info
    feat_ctx = context("features")
    feat_ctx.stage.function()(feat_ctx)
    feat = feat_ctx.info
    print(
        json.dumps(
            {
                "video": video_id,
                "frames": info["frames"],
                "fps": info["frames_per_second"],
                "decode_fps": round(decode_fps, 1),
                "wall_s": round(wall, 2),
                "maxrss_mb": round(maxrss / 1024, 1),
                "vmhwm_mb": round(hwm / 1024, 1) if hwm else None,
                "features_s": feat["seconds"],
                "n_features": feat["features"],
                "maxrss_before_mb": round(rss_before / 1024, 1),
                "threads": torch.get_num_threads(),
            }
        )
    )


def _vm_hwm_kb() -> int | None:
    """Peak resident set of this process image (Linux ``VmHWM``), which exec resets."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _cut_video(src: Path, dst: Path, n: int, fps: float) -> None:
    import cv2

    from pipeline.video import iter_frames

    writer = None
    for _, rgb in iter_frames(src, 0, n):
        if writer is None:
            h, w = rgb.shape[:2]
            writer = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()


def _prepare(out: Path, frames: int, short: int, size: int, width: int, height: int) -> Path:
    """A project with the long and the short video, segmented, and a briefly trained model."""
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.project_file import project_document, write_project_file

    data = out / "data"
    if not (data / "project.yaml").is_file():
        make_dataset(
            data,
            SynthConfig(frames=frames, videos=2, test_videos=1, width=width, height=height, seed=0),
        )
    src = yaml.safe_load((data / "project.yaml").read_text())
    long_video = src["videos"][0]
    short_path = data / "videos" / "short.mp4"
    if not short_path.is_file():
        _cut_video(data / long_video["path"], short_path, short, float(long_video["fps"]))
    project = project_document(
        src["agents"],
        [
            {"id": "long", "path": long_video["path"], "split": "train", "fps": long_video["fps"]},
            {"id": "short", "path": "videos/short.mp4", "split": "test", "fps": long_video["fps"]},
        ],
        workdir=f"work{size}",
        device="cpu",
        stages={
            "discover": {"image_size": size, "epochs": 1, "steps_per_epoch": 3, "batch_size": 2},
            "heatmaps": {"batch_size": 16},
        },
    )
    path = write_project_file(data / f"project{size}.yaml", project)
    stages = _stages()
    Runner(load_project(path, stages=stages), stages=stages).run(until="discover")
    return path


def _machine() -> str:
    cpu = cpu_name()
    return f"{cpu}, {os.cpu_count()} cores, no GPU used (device: cpu), Python {platform.python_version()}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=3000, help="frames of the long video")
    ap.add_argument("--short", type=int, default=300, help="frames of the short cut")
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[128, 256], help="discover image_size values"
    )
    ap.add_argument(
        "--memory-sizes",
        type=int,
        nargs="*",
        default=None,
        help="sizes at which the long video is also run (default: the first size)",
    )
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--out", type=Path, default=Path("/tmp/heatmaps-bench"))
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    ap.add_argument("--child", nargs=2, metavar=("PROJECT", "VIDEO"), help=argparse.SUPPRESS)
    ap.add_argument("--prepare", type=int, metavar="SIZE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.child:
        _child(*args.child)
        return 0
    if args.prepare:
        print(_prepare(args.out, args.frames, args.short, args.prepare, args.width, args.height))
        return 0
    memory_sizes = args.memory_sizes if args.memory_sizes is not None else args.sizes[:1]
    args.out.mkdir(parents=True, exist_ok=True)
    common = [
        "--out",
        str(args.out),
        "--frames",
        str(args.frames),
        "--short",
        str(args.short),
        "--width",
        str(args.width),
        "--height",
        str(args.height),
    ]

    def sub(*extra: str) -> subprocess.CompletedProcess:
        # Everything heavy runs in subprocesses of this small parent: a child's ru_maxrss
        # starts from the size of the process it was forked from, so the parent must not
        # have imported torch or trained a model.
        return subprocess.run(
            [sys.executable, __file__, *common, *extra],
            capture_output=True,
            text=True,
            check=False,
            cwd=REPO,
        )

    rows = []
    for size in args.sizes:
        prep = sub("--prepare", str(size))
        if prep.returncode != 0:
            sys.stderr.write(prep.stderr)
            raise SystemExit(f"preparing size {size} failed")
        project = prep.stdout.strip().splitlines()[-1]
        for vid in ("short", "long") if size in memory_sizes else ("short",):
            res = sub("--child", project, vid)
            if res.returncode != 0:
                sys.stderr.write(res.stderr)
                raise SystemExit(f"child run failed for size {size}, video {vid}")
            r = json.loads(res.stdout.strip().splitlines()[-1])
            r["size"] = size
            rows.append(r)
            log.info("%s", r)
    header = (
        "| input px | video frames | heatmaps frames/s | decode-only frames/s | stage wall s | "
        "peak RSS MB (ru_maxrss / VmHWM) | torch threads | features stage s (columns) |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    lines = [
        f"| {r['size']} | {r['frames']} | {r['fps']:.1f} | {r['decode_fps']:.1f} | {r['wall_s']:.1f} | "
        f"{r['maxrss_mb']:.0f} / {r['vmhwm_mb']:.0f} | {r['threads']} | "
        f"{r['features_s']:.2f} ({r['n_features']}) |"
        for r in rows
    ]
    table = "\n".join([header, *lines])
    print(table)
    if args.markdown:
        text = (
            "## heatmaps stage: throughput and memory (CPU)\n\n"
            f"Machine: {_machine()}. Date: {datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}. "
            f"Load average at the end: {os.getloadavg()[0]:.1f} (the CPU is shared).\n"
            f"Command: `nice -n 10 .venv/bin/python benchmarks/heatmaps_throughput.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}`\n\n"
            f"Synthetic two-mouse video of {args.width}x{args.height} px; the `small` encoder "
            "(width 0.25, the discover default); heatmaps batch 16; every figure from a fresh "
            "subprocess (peak RSS = `ru_maxrss`, including Python, torch and the model).\n\n"
            f"{table}\n"
        )
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
