"""Import CalMS21, Fly vs. Fly, SLEAP or DeepLabCut data into a canonical project.

  bkind import calms21 ROOT --out DIR [--videos DIR] [--skip-missing-videos]
  bkind import flyvsfly ROOT --out DIR [--split train|test] [--skip-missing-videos]
  bkind import sleap FILE.slp|FILE.analysis.h5 --video V --out DIR [--id ID] [--split S]
                     [--test-fraction F] [--agents N]
  bkind import dlc FILE.h5|FILE.csv --video V --out DIR [--id ID] [--split S] [--test-fraction F]

Writes DIR/project.yaml, ground-truth keypoints (DIR/gt/<id>.keypoints.parquet), behaviour
labels (DIR/labels/<id>.parquet) and DIR/sources.csv (video id -> source). CalMS21 and Fly vs.
Fly projects get the paper's stage settings. Importing into a folder that already has a
project.yaml adds (or replaces) the imported videos and keeps the rest.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "format", choices=["calms21", "flyvsfly", "sleap", "dlc"], help="source format"
    )
    parser.add_argument(
        "src",
        help="calms21: folder with calms21_task1_{train,test}.json; flyvsfly: folder tree with "
        "*_track.mat/*_actions.mat; sleap: .slp or analysis .h5; dlc: .h5 or .csv",
    )
    parser.add_argument(
        "--out", required=True, metavar="PROJECT_DIR", help="project folder to write"
    )
    parser.add_argument(
        "--video", metavar="V", help="sleap/dlc: the video (or frame folder) of the file"
    )
    parser.add_argument(
        "--id", dest="video_id", metavar="ID", help="sleap/dlc: video id (default: video file stem)"
    )
    parser.add_argument(
        "--split",
        choices=["train", "test"],
        help="sleap/dlc: split of the video (default train); flyvsfly: split of movies whose "
        "path has no train/test folder",
    )
    parser.add_argument(
        "--test-fraction",
        type=float,
        metavar="F",
        help="sleap/dlc: cut the video into <id>_train (the first frames) and <id>_test (the "
        "last F of them, e.g. 0.2), frame ranges of the same file, so the keypoint "
        "regression can be scored",
    )
    parser.add_argument("--agents", type=int, metavar="N", help="sleap: number of tracks to keep")
    parser.add_argument(
        "--videos",
        metavar="DIR",
        help="calms21: folder in which task1_videos_mp4/ lies (default: SRC)",
    )
    parser.add_argument(
        "--skip-missing-videos",
        action="store_true",
        help="calms21/flyvsfly: leave out sequences without a video instead of failing",
    )


def _check_options(args: argparse.Namespace) -> str | None:
    """A message for an option that does not apply to the chosen format, else ``None``."""
    per_video = args.format in ("sleap", "dlc")
    if per_video and not args.video:
        return f"bkind import {args.format}: --video is required"
    not_for = {
        "--video": (args.video, not per_video),
        "--id": (args.video_id, not per_video),
        "--agents": (args.agents, args.format != "sleap"),
        "--videos": (args.videos, args.format != "calms21"),
        "--skip-missing-videos": (args.skip_missing_videos or None, per_video),
        "--split": (args.split, args.format == "calms21"),
        "--test-fraction": (args.test_fraction, not per_video),
    }
    for opt, (value, wrong) in not_for.items():
        if value is not None and wrong:
            return f"bkind import {args.format}: {opt} does not apply to this format"
    if args.test_fraction is not None and args.split is not None:
        return f"bkind import {args.format}: give --split or --test-fraction, not both"
    return None


def run(args: argparse.Namespace) -> int:
    from bkind.project import load_project
    from pipeline.errors import UsageError

    problem = _check_options(args)
    if problem:
        raise UsageError(problem)
    if args.format == "calms21":
        from pipeline.formats.calms21 import import_calms21

        path = import_calms21(args.src, args.out, args.videos, args.skip_missing_videos)
    elif args.format == "flyvsfly":
        from pipeline.formats.flyvsfly import import_flyvsfly

        path = import_flyvsfly(args.src, args.out, args.split, args.skip_missing_videos)
    elif args.format == "sleap":
        from pipeline.formats.sleap import import_sleap

        path = import_sleap(
            args.src,
            args.video,
            args.out,
            args.video_id,
            args.split or "train",
            args.agents,
            test_fraction=args.test_fraction,
        )
    else:
        from pipeline.formats.dlc import import_dlc

        path = import_dlc(
            args.src,
            args.video,
            args.out,
            args.video_id,
            args.split or "train",
            test_fraction=args.test_fraction,
        )
    project = load_project(path)
    splits = {s: len(project.split(s)) for s in ("train", "test")}
    print(
        f"wrote {path}: {len(project.videos)} video(s) "
        f"({splits['train']} train, {splits['test']} test), {project.agents} agent(s)"
    )
    print(f"next: bkind run {path}")
    return 0
