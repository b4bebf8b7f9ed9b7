"""Speed of the synthetic world: simulation, rendering, and writing a dataset to disk.

Prints a markdown table. ``simulate`` is building the :class:`World` (schedule + motion +
keypoints for all frames), ``render`` the frame loop (drawing, blur, lighting, noise,
visibility), ``write`` the whole ``make_dataset`` path per frame (render + mp4 encoding +
mask PNGs + Parquet), single-threaded OpenCV.

    .venv/bin/python benchmarks/synth_render.py [--frames 300]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import cv2

from evaluation.synth import SynthConfig, World
from evaluation.synth.dataset import write_video

CASES = (
    ("mouse", 2, 256, 256),
    ("mouse", 2, 1024, 570),
    ("fly", 2, 256, 256),
    ("fly", 2, 1024, 570),
    ("mouse", 10, 256, 256),
)


def bench(body: str, agents: int, width: int, height: int, frames: int) -> dict[str, float]:
    cfg = SynthConfig(body=body, agents=agents, width=width, height=height, frames=frames, seed=0)
    t0 = time.perf_counter()
    world = World(cfg, 0)
    t1 = time.perf_counter()
    for _ in world.frames():
        pass
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_video(World(cfg, 0), Path(tmp))
    t3 = time.perf_counter()
    return {
        "simulate": frames / (t1 - t0),
        "render": frames / (t2 - t1),
        "write": frames / (t3 - t2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(
        f"machine: {platform.processor() or platform.machine()}, OpenCV {cv2.__version__}, "
        f"{args.frames} frames per case, single thread\n"
    )
    print(
        "| body | agents | size | simulate (frames/s) | render (frames/s) | write mp4 + GT (frames/s) |"
    )
    print("|---|---|---|---|---|---|")
    for body, agents, w, h in CASES:
        r = bench(body, agents, w, h, args.frames)
        print(
            f"| {body} | {agents} | {w}x{h} | {r['simulate']:.0f} | {r['render']:.0f} | {r['write']:.0f} |"
        )


if __name__ == "__main__":
    main()
