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
import pyarrow.parquet as pq

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.input_tables import (
    InputError,
    check_frame_range,
    integer_column,
    iter_input,
    read_input,
    require_columns,
    rows_of_video,
)
from pipeline.keypoints_gt import check_keypoints
from pipeline.labels import check_labels
from pipeline.video import VideoInfo, probe

log = logging.getLogger(__name__)


def check_masks(path: Path, video_id: str, info: VideoInfo) -> list[str]:
    """Check a masks_gt file (the segment masks contract) against its video.

    Only the frame and size columns are read (the label maps are not decoded).

    Raises
    ------
    InputError
        A missing column, no rows for the video, a repeated frame, a frame size other than
        the video's, or frames well past the video's end.
    """
    what = "masks_gt"
    names = pq.read_schema(path).names if path.is_file() else []
    if path.is_file() and "labels_png" not in names:
        raise InputError(f"{path}: masks_gt lacks column 'labels_png'")
    cols = [c for c in ("video_id", "frame", "height", "width") if c in names]
    table = read_input(path, what, cols or None)
    require_columns(table, path, what, ("frame", "height", "width"))
    table = rows_of_video(table, path, what, video_id)
    frames = integer_column(table, "frame", path, what)
    uniq, counts = np.unique(frames, return_counts=True)
    if (counts > 1).any():
        raise InputError(
            f"{path}: masks_gt of video {video_id!r} has frame {int(uniq[counts > 1][0])} twice"
        )
    hw = np.stack(
        [
            integer_column(table, "height", path, what),
            integer_column(table, "width", path, what),
        ],
        axis=1,
    )
    off = (hw[:, 0] != info.height) | (hw[:, 1] != info.width)
    if off.any():
        i = int(np.argmax(off))
        raise InputError(
            f"{path}: masks_gt of video {video_id!r}: frame {int(frames[i])} is "
            f"{int(hw[i, 1])}x{int(hw[i, 0])}, the video is {info.width}x{info.height}"
        )
    return check_frame_range(frames, info.n_frames, path, what, video_id)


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
        warnings += check_labels(read_input(video.labels, "labels"), video.labels, video.id, info)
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
