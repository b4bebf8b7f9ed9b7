"""Peak memory and speed of every stage on an hour-long video against 3,000 frames of it.

``bkind synth`` writes two videos of ``--frames`` frames each (default 108,000: one hour at
30 fps, at a small frame size); two projects read them, one whole (``long``) and one cut to the
first ``--short`` frames of each (``short``, through the project's ``frames:`` range), with the
same CPU-sized stage settings. Every stage of the product runs in a process of its own
(``python -m bkind run P --stage S``), whose peak resident memory is read from the kernel
(``os.wait4``), so each figure is that stage's alone. Memory that does not grow with the video
is the claim: the table gives the long/short ratio per stage, which should stay below 1.2.

The two projects run one after the other on the same machine (training stages run a fixed
number of steps, so their wall time does not grow with the video either).

Usage::

    nice -n 10 .venv/bin/python benchmarks/long_video.py [--frames 108000] [--short 3000]

Writes the videos and work folders under ``--workdir`` (default ``runs/long_video``) and the
table to ``benchmarks/results/long_video.md``.
"""

from __future__ import annotations

import argparse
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

#: CPU-sized settings: training at a fixed small budget (it does not grow with the video).
STAGES = {
    "segment": {"method": "background"},
    "discover": {"keypoints": 8, "epochs": 1, "steps_per_epoch": 30, "overlay_samples": 2},
    "classify": {"seeds": [42], "epochs": 1, "channels": [16, 16, 16]},
    "evaluate": {},
}


def run_stage(project: Path, stage: str, log: Path) -> tuple[float, float]:
    """Run one stage in its own process; its wall seconds and peak resident memory (MB)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "bkind", "-q", "run", str(project), "--stage", stage]
    t0 = time.perf_counter()
    with open(log, "ab") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed; see {log}")
    # ru_maxrss is in kilobytes on Linux (bytes on macOS).
    scale = 1 / 1024 if sys.platform != "darwin" else 1 / 2**20
    return seconds, usage.ru_maxrss * scale


def write_projects(data: Path, short: int) -> dict[str, Path]:
    """The ``long`` and ``short`` projects over the synthetic videos in ``data``."""
    base = yaml.safe_load((data / "project.yaml").read_text())
    out = {}
    for name in ("long", "short"):
        doc = dict(base, workdir=f"work_{name}", stages=STAGES)
        if name == "short":
            doc["videos"] = [dict(v, frames=[0, short]) for v in base["videos"]]
        path = data / f"{name}.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        out[name] = path
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=108_000, help="frames per long video")
    parser.add_argument("--short", type=int, default=3000, help="frames of the short run")
    parser.add_argument("--size", default="96x96", help="frame size WxH (default 96x96)")
    parser.add_argument("--workdir", type=Path, default=ROOT / "runs" / "long_video")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/long_video.md")
    args = parser.parse_args()

    from stages import STAGES as PRODUCT

    data = args.workdir / f"synth_{args.frames}_{args.size}"
    if not (data / "project.yaml").is_file():
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "bkind", "-q", "synth", str(data), "--frames",
             str(args.frames), "--videos", "2", "--size", args.size, "--seed", "11"],
            check=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        print(f"synth: {2 * args.frames} frames in {time.perf_counter() - t0:.0f} s")
    projects = write_projects(data, args.short)
    results: dict[str, dict[str, tuple[float, float]]] = {}
    for name in ("short", "long"):
        results[name] = {}
        for st in PRODUCT:
            seconds, mb = run_stage(projects[name], st.name, data / f"{name}.log")
            results[name][st.name] = (seconds, mb)
            print(f"{name:>5} {st.name:<10} {seconds:8.1f} s {mb:8.0f} MB", flush=True)

    frames = {"short": 2 * args.short, "long": 2 * args.frames}
    lines = [
        f"Long-video benchmark, {date.today()}, {cpu_name()}, {os.cpu_count()} cores; two "
        f"synthetic videos of {args.frames} frames at {args.size} (long) against their first "
        f"{args.short} frames (short); stage settings {STAGES}.",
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
