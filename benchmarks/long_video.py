"""Peak memory and speed of every stage on an hour-long video against 3,000 frames of it.

``bkind synth`` writes a train and a test video of ``--short`` frames (default 3,000, at a
small frame size); the ``short`` project reads them as they are, the ``long`` one reads the
same train video and the test clip tiled end to end to ``--frames`` frames (default 108,000:
one hour at 30 fps), its labels, keypoints and masks tiled to match. The per-video stages
(segment, heatmaps, features, prediction) and evaluate then see a one-hour video; the training
stages see the same train video in both (they run a fixed number of steps). Every stage of the
product runs in a process of its own (``python -m bkind run P --stage S``), whose peak
resident memory is read from the kernel (``os.wait4``), so each figure is that stage's alone.
Memory that does not grow with the video is the claim: the table gives the long/short ratio
per stage, which should stay below 1.2.

Usage::

    nice -n 10 .venv/bin/python benchmarks/long_video.py [--frames 108000] [--short 3000]

Writes the videos and work folders under ``--workdir`` (default ``runs/long_video``) and the
table to ``benchmarks/results/long_video.md``. ``--stages segment features`` re-runs those
stages alone on that work folder (after a change to them) and keeps the others' figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import cpu_name  # noqa: E402
from pipeline.project_file import write_project_file  # noqa: E402
from pipeline.store import atomic_write_json  # noqa: E402

#: CPU-sized settings: training at a fixed small budget (it does not grow with the video).
STAGES = {
    "segment": {"method": "background"},
    "discover": {"keypoints": 8, "epochs": 1, "steps_per_epoch": 30, "overlay_samples": 2},
    "classify": {"seeds": [42], "epochs": 1, "channels": [16, 16, 16]},
    "evaluate": {},
}


#: Runs its arguments as a process and writes "exit code, peak RSS" to the file it is given.
#: A child's peak RSS counts its parent's at the fork (Linux keeps the larger across exec), so
#: the stage is started from this small launcher, not from the benchmark, which holds a whole
#: clip of frames: measured from the benchmark itself, every stage showed at least ~370 MB.
_LAUNCHER = """
import os, subprocess, sys
proc = subprocess.Popen(sys.argv[2:])
_, status, usage = os.wait4(proc.pid, 0)
with open(sys.argv[1], "w") as fh:
    fh.write(f"{os.waitstatus_to_exitcode(status)} {usage.ru_maxrss}")
"""


def run_stage(project: Path, stage: str, log: Path) -> tuple[float, float]:
    """Run one stage in its own process; its wall seconds and peak resident memory (MB)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "bkind", "-q", "run", str(project), "--stage", stage, "--force"]
    result = log.with_suffix(".peak")
    t0 = time.perf_counter()
    with open(log, "ab") as fh:
        subprocess.run(
            [sys.executable, "-c", _LAUNCHER, str(result), *cmd],
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=env,
            check=True,
        )
    seconds = time.perf_counter() - t0
    code, maxrss = map(int, result.read_text().split())
    result.unlink()
    if code != 0:
        raise SystemExit(f"{' '.join(cmd)} failed; see {log}")
    # ru_maxrss is in kilobytes on Linux (bytes on macOS).
    scale = 1 / 1024 if sys.platform != "darwin" else 1 / 2**20
    return seconds, maxrss * scale


def tile_video(data: Path, video: dict, frames: int, out: Path) -> dict:
    """``video`` repeated end to end up to ``frames`` frames, with its side inputs to match.

    Rendering an hour of the synthetic world takes hours on two cores; a tiled clip is a
    long video to every stage (they stream frames and never look back further than a window).
    """
    import cv2
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(data / video["path"]))
    clip = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        clip.append(frame)
    cap.release()
    n = len(clip)
    h, w = clip[0].shape[:2]
    path = out / f"{video['id']}_long.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), video["fps"], (w, h))
    for i in range(frames):
        writer.write(clip[i % n])
    writer.release()
    entry = dict(video, path=str(path.relative_to(data)))
    for key in ("labels", "keypoints_gt", "masks_gt"):
        if key not in video:
            continue
        table = pq.read_table(data / video[key])
        parts = []
        for k in range(0, frames, n):
            part = table.filter(pc.less(table["frame"], min(n, frames - k)))
            frame = pc.add(part["frame"], pa.scalar(k, part.schema.field("frame").type))
            parts.append(part.set_column(part.schema.get_field_index("frame"), "frame", frame))
        target = out / Path(video[key]).name
        pq.write_table(pa.concat_tables(parts), target)
        entry[key] = str(target.relative_to(data))
    return entry


def write_projects(data: Path, frames: int) -> dict[str, Path]:
    """The ``short`` project (the synthetic videos) and the ``long`` one (its test video tiled)."""
    base = yaml.safe_load((data / "project.yaml").read_text())
    long_dir = data / f"long_{frames}"
    videos = [
        v if v["split"] == "train" else tile_video(data, v, frames, long_dir)
        for v in base["videos"]
    ]
    out = {}
    for name, vids in (("short", base["videos"]), ("long", videos)):
        doc = dict(base, workdir=f"work_{name}", stages=STAGES, videos=vids)
        out[name] = write_project_file(data / f"{name}.yaml", doc)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=108_000, help="frames per long video")
    parser.add_argument("--short", type=int, default=3000, help="frames of the short run")
    parser.add_argument("--size", default="96x96", help="frame size WxH (default 96x96)")
    parser.add_argument("--workdir", type=Path, default=ROOT / "runs" / "long_video")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/long_video.md")
    parser.add_argument(
        "--stages",
        nargs="+",
        metavar="STAGE",
        help="re-run only these stages (forced) on the outputs of an earlier run in --workdir; "
        "the other stages' figures are that run's (results.json)",
    )
    args = parser.parse_args()

    from stages import STAGES as PRODUCT

    data = args.workdir / f"synth_{args.short}_{args.size}"
    if not (data / "project.yaml").is_file():
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "bkind", "-q", "synth", str(data), "--frames",
             str(args.short), "--videos", "2", "--size", args.size, "--seed", "11"],
            check=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        print(f"synth: {2 * args.short} frames in {time.perf_counter() - t0:.0f} s")
    projects = write_projects(data, args.frames)
    saved = data / "results.json"
    if args.stages:
        if not saved.is_file():
            raise SystemExit(f"--stages needs an earlier full run in {data} ({saved.name})")
        results = json.loads(saved.read_text())
    else:
        results = {"short": {}, "long": {}}
    for name in ("short", "long"):
        for st in PRODUCT:
            if args.stages and st.name not in args.stages:
                continue
            seconds, mb = run_stage(projects[name], st.name, data / f"{name}.log")
            results[name][st.name] = (seconds, mb)
            print(f"{name:>5} {st.name:<10} {seconds:8.1f} s {mb:8.0f} MB", flush=True)
            atomic_write_json(saved, results)

    frames = {"short": 2 * args.short, "long": args.short + args.frames}
    lines = [
        f"Long-video benchmark, {date.today()}, {cpu_name()}, {os.cpu_count()} cores; a "
        f"synthetic train video of {args.short} frames and a test video of {args.short} frames "
        f"(short) or the same clip tiled to {args.frames} frames (long), {args.size}; stage "
        f"settings {STAGES}.",
        "",
        "| stage | short: s | short: peak MB | long: s | long: peak MB | memory long/short "
        "| long: frames/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for st in PRODUCT:
        (s_s, s_mb), (l_s, l_mb) = results["short"][st.name], results["long"][st.name]
        lines.append(
            f"| {st.name} | {s_s:.1f} | {s_mb:.0f} | {l_s:.1f} | {l_mb:.0f} | {l_mb / s_mb:.2f} "
            f"| {frames['long'] / l_s:.0f} |"
        )
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
