"""The side inputs of a project, checked against their videos before anything runs.

A video may come with behaviour ``labels``, ground-truth keypoints (``keypoints_gt``) and
ground-truth masks (``masks_gt``). Each is read for its schema (required columns and their
types), its rows for the video, its frame numbers against the video's frame count and, for
keypoints and masks, its coordinates or frame size against the video's frame size.
``bkind run`` does this for every video it covers before any stage runs, ``bkind check`` does
only this, and ``bkind import`` does it for the tables it writes: a labels file without a
``behavior`` column then fails in a second, not after hours of segmentation and training.

The labels and keypoints checks live with their contracts (:func:`pipeline.labels.check_labels`,
:func:`pipeline.keypoints_gt.check_keypoints`); the masks_gt check is here, with the
whole-project check (:func:`check_inputs`) that runs them all.

Errors (:class:`~pipeline.input_tables.InputError`) name the file, the video, the column and
the numbers. A small overhang (frames up to :func:`~pipeline.input_tables.overhang_tolerance`
past the last frame, which a container's estimated frame count can cause, or points a little
outside the frame) is a warning: those rows are ignored by the stages.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.input_tables import (
    CHECK_ROWS,
    ColumnCheck,
    FrameRange,
    InputError,
    RepeatedRows,
    VideoRows,
    iter_input,
    require_columns,
)
from pipeline.keypoints_gt import check_keypoints
from pipeline.labels import check_labels
from pipeline.video import VideoInfo, probe

log = logging.getLogger(__name__)


def check_masks(path: Path, video_id: str, info: VideoInfo) -> list[str]:
    """Check a masks_gt file (the segment masks contract) against its video.

    Only the frame and size columns are read (the label maps are not decoded), in batches of
    :data:`~pipeline.input_tables.CHECK_ROWS` rows, with the verdict of the whole table.

    Raises
    ------
    InputError
        A missing column, no rows for the video, a repeated frame, a frame size other than
        the video's, or frames well past the video's end.
    """
    what = "masks_gt"
    names = []
    if path.is_file():  # a missing file is iter_input's error
        try:
            names = pq.read_schema(path).names
        except (pa.ArrowException, OSError) as exc:
            raise InputError(f"{path}: {what} is not a readable Parquet file ({exc})") from exc
        if "labels_png" not in names:
            raise InputError(f"{path}: masks_gt lacks column 'labels_png'")
    cols = [c for c in ("video_id", "frame", "height", "width") if c in names]
    videos = VideoRows(path, what, video_id)
    frame, height, width = (ColumnCheck(c, path, what, True) for c in ("frame", "height", "width"))
    repeats = RepeatedRows(info.n_frames)
    frames = FrameRange(info.n_frames)
    twice: int | None = None  # the lowest repeated frame
    off: str | None = None  # the first frame of another size
    for part in iter_input(path, what, cols or None, CHECK_ROWS):
        require_columns(part, path, what, ("frame", "height", "width"))
        part = videos.rows(part)
        f = frame.values(part)
        if f is None:
            continue  # frame.finish() raises
        repeat = repeats.add(f, np.zeros(len(f), np.int64))
        if repeat.any():
            low = int(f[repeat].min())
            twice = low if twice is None else min(twice, low)
        frames.add(f)
        # Every batch's sizes, also once a frame of another size is found: an empty height
        # of a later batch is the error to report.
        h, w = height.values(part), width.values(part)
        if h is None or w is None or off is not None:
            continue
        wrong = (h != info.height) | (w != info.width)
        if wrong.any():
            i = int(np.argmax(wrong))
            off = f"frame {int(f[i])} is {int(w[i])}x{int(h[i])}"
    videos.finish()
    frame.finish()
    if twice is not None:
        raise InputError(f"{path}: masks_gt of video {video_id!r} has frame {twice} twice")
    height.finish()
    width.finish()
    if off is not None:
        raise InputError(
            f"{path}: masks_gt of video {video_id!r}: {off}, the video is {info.width}x{info.height}"
        )
    return frames.check(path, what, video_id)


def check_video(video: VideoSpec, open_video: bool = False) -> list[str]:
    """Check the labels, keypoints_gt and masks_gt files of one project video; warnings.

    The video is probed (frame count and size from the container; a frame folder's count is
    exact, and its file names are checked) when it has side inputs, or always with
    ``open_video`` (``bkind check``).
    """
    files = (video.labels, video.keypoints_gt, video.masks_gt)
    if all(f is None for f in files) and not open_video:
        return []
    info = probe(video.source, video.fps)
    warnings: list[str] = []
    if video.labels is not None:
        table = iter_input(video.labels, "labels")
        warnings += check_labels(table, video.labels, video.id, info)
    if video.keypoints_gt is not None:
        table = iter_input(video.keypoints_gt, "keypoints_gt")
        warnings += check_keypoints(table, video.keypoints_gt, video.id, info)
    if video.masks_gt is not None:
        warnings += check_masks(video.masks_gt, video.id, info)
    return warnings


def check_inputs(
    project: Project, videos: Sequence[VideoSpec] | None = None, open_videos: bool = False
) -> dict[str, Any]:
    """Check every side input of ``videos`` (default: all of the project's) before a run.

    Every video is checked, so one call reports every bad file; warnings are logged.
    ``open_videos``: also open the videos without side inputs (frame count, size, the
    names of a frame folder's files).

    Returns
    -------
    dict
        ``videos`` (how many were checked), ``files`` (how many side-input files) and
        ``warnings`` (their messages).

    Raises
    ------
    InputError
        Naming each bad file (one line per file) when any is invalid.
    """
    videos = list(project.videos if videos is None else videos)
    errors: list[str] = []
    warnings: list[str] = []
    files = 0
    for v in videos:
        files += sum(p is not None for p in (v.labels, v.keypoints_gt, v.masks_gt))
        try:
            warnings += check_video(v, open_videos)
        except BkindError as exc:
            errors.append(str(exc))
    for w in warnings:
        log.warning("%s", w)
    if len(errors) == 1:
        raise InputError(errors[0])
    if errors:
        raise InputError(
            f"{project.path}: {len(errors)} videos have invalid inputs:\n  " + "\n  ".join(errors)
        )
    return {"videos": len(videos), "files": files, "warnings": warnings}
