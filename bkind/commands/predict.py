"""Apply a trained project to a new video (``bkind predict PROJECT.yaml --video NEW.mp4``).

Adds the video to the project file as an unlabelled test video (its id from the file name,
or ``--id``; a video already in the project under that path is reused), then runs segment,
heatmaps, features and predict for that video only, and evaluate, which writes its bouts
(``evaluate/bouts.csv``) and its ethogram (``evaluate/<video>.ethogram.png``). It never
trains: when the keypoint model (discover) or the classifier (classify) is missing or stale,
it stops before anything runs and the project file is left as it was. ``bkind run`` after
adding the video to the project file by hand does the same, and trains what is stale.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

TRAINING_STAGES = ("discover", "classify")
"""Stages that train a model; ``bkind predict`` refuses to run them."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file of a trained project")
    parser.add_argument(
        "--video", required=True, metavar="PATH", help="the new video file or frame folder"
    )
    parser.add_argument(
        "--id", dest="video_id", metavar="ID", help="its video id (default: from the file name)"
    )
    parser.add_argument(
        "--fps", type=float, help="its frame rate, overriding the container's (optional)"
    )


def _entry(project, args: argparse.Namespace) -> tuple[dict[str, Any] | None, str]:
    """The new video entry (None when the video is already in the project) and its id."""
    from pipeline.errors import BkindError
    from pipeline.formats.importing import sanitize_video_id
    from pipeline.project_file import video_entry

    where = project.path
    video = Path(args.video).expanduser()
    if not video.exists():
        raise BkindError(f"--video: {video} does not exist")
    video = video.resolve()
    same = [v for v in project.videos if v.path.resolve() == video]
    if args.video_id is not None:
        same = [v for v in same if v.id == args.video_id] or same
    if same:
        if len(same) > 1:
            ids = ", ".join(v.id for v in same)
            raise BkindError(
                f"{where}: {video} is in the project as several videos ({ids}): choose one "
                "with --id"
            )
        v = same[0]
        if args.video_id is not None and args.video_id != v.id:
            raise BkindError(
                f"{where}: {video} is already in the project as video {v.id!r}, not "
                f"{args.video_id!r}"
            )
        if args.fps is not None and v.fps != args.fps:
            raise BkindError(
                f"{where}: video {v.id!r} is already in the project with fps {v.fps}; edit the "
                "project file to change it"
            )
        log.info("%s is already in the project as video %s", video, v.id)
        return None, v.id
    vid = args.video_id or sanitize_video_id(video.stem if video.is_file() else video.name)
    taken = {v.id: v for v in project.videos}
    if vid in taken:
        raise BkindError(
            f"{where}: video id {vid!r} is already in the project for {taken[vid].path}; give "
            "the new video another id with --id"
        )
    return video_entry(where.parent, vid, video, "test", fps=args.fps), vid


def check_no_training(runner, video_id: str, shown: str) -> None:
    """Refuse (:class:`~pipeline.errors.BkindError`) a run that would do more than predict.

    What a plain ``bkind run`` would do must be the video's own per-video units and
    ``evaluate``: a training stage (discover, classify) or another video's unit that is
    not fresh means the project is not trained and up to date, and the message says what
    is stale and to run ``bkind run`` first.
    """
    from pipeline.errors import BkindError

    if "predict" not in runner.prune(runner.order):
        raise BkindError(
            f"{shown}: no video has behaviour labels, so the project has no classifier to apply"
        )
    others = [
        (st, vid, reason)
        for st, vid, reason in runner.plan()
        if st.name != "evaluate" and vid != video_id
    ]
    # A model that would be trained is the message that matters; other videos' units next.
    others.sort(key=lambda unit: unit[0].name not in TRAINING_STAGES)
    if others:
        st, vid, reason = others[0]
        unit = st.name if vid is None else f"{st.name}/{vid}"
        state = reason.startswith(("missing", "stale", "running"))
        what = f"is {reason}" if state else f"would re-run ({reason})"
        why = (
            "bkind predict applies the trained models and never trains"
            if st.name in TRAINING_STAGES
            else "bkind predict only adds a video to an up-to-date project"
        )
        raise BkindError(f"{shown}: {unit} {what}: {why}; run `bkind run {shown}` first")


def run(args: argparse.Namespace) -> int:
    from bkind.project import Runner, load_project
    from pipeline.errors import BkindError
    from pipeline.project_file import add_video

    project = load_project(args.project)
    shown = args.project
    entry, vid = _entry(project, args)

    def check(candidate: Path) -> None:
        try:
            check_no_training(Runner(load_project(candidate)), vid, shown)
        except BkindError as exc:
            # Messages name the file they read: the candidate, which is the project-to-be.
            raise BkindError(str(exc).replace(str(candidate), str(project.path))) from None

    if entry is None:
        check(project.path)
    else:
        add_video(project.path, entry, check=check)
        log.info("added video %s (%s) to %s as a test video", vid, entry["path"], shown)
        project = load_project(project.path)
    runner = Runner(project)
    runner.run(video=vid)
    if runner.status(runner.stages["evaluate"], None).state != "fresh":
        runner.run(stage="evaluate")
    _report(project, vid)
    return 0


def _report(project, vid: str) -> None:
    """Print where the video's predictions, bouts and ethogram are."""
    import pandas as pd

    work = project.workdir
    bouts = pd.read_parquet(work / "evaluate" / "bouts.parquet")
    mine = bouts[bouts["video_id"] == vid]
    counts = ", ".join(f"{b} {n}" for b, n in mine["behaviour"].value_counts().sort_index().items())
    ethogram = work / "evaluate" / f"{vid}.ethogram.png"
    print(f"video {vid}:")
    print(f"  predictions  {work / 'predict' / f'{vid}.parquet'} (probabilities per frame, seed)")
    n = f"{len(mine)} bout" + ("" if len(mine) == 1 else "s")
    print(f"  bouts        {work / 'evaluate' / 'bouts.csv'} ({n}: {counts or 'none'})")
    if ethogram.is_file():
        print(f"  ethogram     {ethogram}")
    elif project.video(vid).split == "test":
        print("  ethogram     in the report (the video has labels: truth against prediction)")
    else:
        print("  ethogram     none (a labelled train video)")
    print(f"  report       {work / 'evaluate' / 'report.html'}")
