"""Write a synthetic multi-animal dataset with exact ground truth and a ready project YAML.

The output folder gets videos, ground-truth keypoints and masks, behaviour labels (all
Parquet) and ``project.yaml`` (first videos train, last one test), ready for ``bkind run``.
"""

from __future__ import annotations

import argparse
import re

_SIZE_RE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (e.g. ``256x256``) into ``(width, height)``."""
    m = _SIZE_RE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT in pixels such as 256x256 or 1024x570, got {text!r}"
        )
    return int(m.group(1)), int(m.group(2))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output folder (created; files of the same names are replaced)")
    parser.add_argument(
        "--agents", type=int, default=2, help="animals per video, 1..20 (default 2)"
    )
    parser.add_argument(
        "--frames", type=int, default=900, help="frames per video (default 900 = 30 s at 30 fps)"
    )
    parser.add_argument(
        "--videos",
        type=int,
        default=2,
        help="videos, at least 2; the last is the test split (default 2)",
    )
    parser.add_argument(
        "--test-videos",
        type=int,
        default=1,
        help="how many of the last videos are test videos (default 1)",
    )
    parser.add_argument(
        "--size",
        type=parse_size,
        default=(256, 256),
        metavar="WxH",
        help="frame size (default 256x256)",
    )
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    parser.add_argument(
        "--appearance",
        choices=("same", "different"),
        default="same",
        help="same: identical animals (default); different: black and white",
    )
    parser.add_argument(
        "--body", choices=("mouse", "fly"), default="mouse", help="body model (default mouse)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--format",
        dest="frame_format",
        choices=("mp4", "png"),
        default="mp4",
        help="mp4 video (default) or a folder of PNG frames per video",
    )
    parser.add_argument(
        "--leave-fov", action="store_true", help="animals sometimes leave the view and come back"
    )
    parser.add_argument("--no-blur", dest="blur", action="store_false", help="no optical blur")
    parser.add_argument(
        "--noise", type=float, default=4.0, help="sensor noise std in grey levels (default 4)"
    )
    parser.add_argument(
        "--rest",
        type=lambda text: tuple(p.strip() for p in text.split(",") if p.strip()),
        default=(),
        metavar="PARTS",
        help="thirds of each video in which every animal rests still: start, middle, end, "
        "comma-separated (default none)",
    )
    parser.add_argument(
        "--huddle",
        dest="huddle_s",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="seconds of a huddle (all animals pressed together) mid-video (default 0: none)",
    )


def run(args: argparse.Namespace) -> int:
    from evaluation.synth import SynthConfig, SynthConfigError, make_dataset
    from pipeline.errors import UsageError

    width, height = args.size
    try:
        cfg = SynthConfig(
            agents=args.agents,
            frames=args.frames,
            videos=args.videos,
            test_videos=args.test_videos,
            width=width,
            height=height,
            fps=args.fps,
            appearance=args.appearance,
            body=args.body,
            seed=args.seed,
            blur=args.blur,
            leave_fov=args.leave_fov,
            frame_format=args.frame_format,
            noise=args.noise,
            rest=args.rest,
            huddle_s=args.huddle_s,
        )
    except SynthConfigError as exc:
        raise UsageError(str(exc)) from exc
    path = make_dataset(args.out, cfg)
    print(path)
    return 0
