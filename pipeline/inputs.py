"""The side inputs of a project, checked against their videos before anything runs.

A video may come with behaviour ``labels``, ground-truth keypoints (``keypoints_gt``) and
ground-truth masks (``masks_gt``). Each is read here for its schema (required columns and
their types), its rows for the video, its frame numbers against the video's frame count and,
for keypoints and masks, its coordinates or frame size against the video's frame size.
``bkind run`` does this for every video it covers before any stage runs, ``bkind check`` does
only this, and ``bkind import`` does it for the tables it writes: a labels file without a
``behavior`` column then fails in a second, not after hours of segmentation and training.

Errors (:class:`InputError`) name the file, the video, the column and the numbers. A small
overhang (frames up to :func:`overhang_tolerance` past the last frame, which a container's
estimated frame count can cause, or points a little outside the frame) is a warning: those
rows are ignored by the stages.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.video import VideoInfo, probe

log = logging.getLogger(__name__)

POINT_MARGIN = 0.1
"""Visible points more than one pixel, and up to this fraction of the frame's width (height),
outside it are a warning (a body part at the edge of the view); further out they are an error
(another video's or another resolution's coordinates)."""


class InputError(BkindError):
    """A labels, keypoints_gt or masks_gt file does not fit its contract or its video."""


def overhang_tolerance(n_frames: int) -> int:
    """Frames past the video's end that are a warning rather than an error (1%, at least 2)."""
    return max(2, n_frames // 100)


def _read(path: Path, what: str, columns: Sequence[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise InputError(f"{path}: {what} file does not exist")
    try:
        return pq.read_table(path, columns=list(columns) if columns else None)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: {what} is not a readable Parquet file ({exc})") from exc


def _require(table: pa.Table, path: Path | str, what: str, columns: Sequence[str]) -> None:
    missing = [c for c in columns if c not in table.schema.names]
    if missing:
        raise InputError(
            f"{path}: {what} has no column {', '.join(repr(c) for c in missing)} "
            f"(needs {', '.join(columns)})"
        )


def _type_name(t: pa.DataType) -> str:
    return "text" if pa.types.is_string(t) or pa.types.is_large_string(t) else str(t)


def _numeric_column(
    table: pa.Table, column: str, path: Path | str, what: str, holds: str
) -> pa.ChunkedArray:
    """``column`` when it holds integers or floats; an error names its type and a value."""
    col = table.column(column)
    if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
        example = next((v for v in col.to_pylist() if v is not None), None)
        raise InputError(
            f"{path}: {what} column {column!r} holds {_type_name(col.type)} values "
            f"(e.g. {example!r}); it must hold {holds}"
        )
    return col


def _integers(table: pa.Table, column: str, path: Path | str, what: str) -> np.ndarray:
    """The integer values of ``column``; an error names a non-integer type or value."""
    col = _numeric_column(table, column, path, what, "integer frame numbers")
    if col.null_count:
        raise InputError(f"{path}: {what} column {column!r} has {col.null_count} empty value(s)")
    values = col.to_numpy(zero_copy_only=False)
    if pa.types.is_floating(col.type):
        bad = ~np.isfinite(values) | (np.mod(values, 1) != 0)
        if bad.any():
            raise InputError(
                f"{path}: {what} column {column!r} holds a non-integer value "
                f"{values[bad][0]!r}; it must hold integer frame numbers"
            )
    return values.astype(np.int64)


def _numbers(table: pa.Table, column: str, path: Path | str, what: str) -> np.ndarray:
    """The values of a numeric column as float64 (nulls as NaN)."""
    col = _numeric_column(table, column, path, what, "numbers (pixels)")
    return col.to_numpy(zero_copy_only=False).astype(np.float64)


def _rows_of(table: pa.Table, path: Path | str, what: str, video_id: str) -> pa.Table:
    """The rows of ``video_id`` when the table has a ``video_id`` column (else all of them)."""
    if "video_id" not in table.schema.names:
        return table
    ids = table.column("video_id").cast(pa.string()).to_numpy(zero_copy_only=False)
    keep = ids == video_id
    if len(ids) and not keep.any():
        # A file with rows but none for this video is a mislabelled entry, not "no labels".
        found = sorted({str(i) for i in ids})
        raise InputError(
            f"{path}: {what} has no rows for video {video_id!r} (file has {found[:5]})"
        )
    return table.filter(pa.array(keep))


def _frame_range(
    frames: np.ndarray, n_frames: int, path: Path | str, what: str, video_id: str
) -> list[str]:
    """Check frame numbers against a video of ``n_frames`` frames; warnings for an overhang."""
    if frames.size == 0:
        return []
    lo, hi = int(frames.min()), int(frames.max())
    if lo < 0:
        raise InputError(f"{path}: {what} of video {video_id!r} has negative frame {lo}")
    if n_frames <= 0 or hi < n_frames:
        return []
    beyond = int(np.unique(frames[frames >= n_frames]).size)
    msg = (
        f"{path}: {what} of video {video_id!r} reach frame {hi}, but the video has {n_frames} "
        f"frames (0..{n_frames - 1}); {beyond} frame(s) lie beyond its end"
    )
    if hi - (n_frames - 1) > overhang_tolerance(n_frames):
        raise InputError(msg + " (another video's or the whole file's frame numbers?)")
    return [msg + "; they are ignored"]


def _point_range(
    x: np.ndarray,
    y: np.ndarray,
    frames: np.ndarray,
    info: VideoInfo,
    path: Path | str,
    video_id: str,
) -> list[str]:
    """Check visible points against the frame size; warnings for points just outside it."""
    w, h = info.width, info.height
    # Pixels outside the frame; up to one pixel is the slack of pixel-centre conventions.
    px_x, px_y = np.maximum(-x, x - w), np.maximum(-y, y - h)
    out = np.maximum(px_x / w, px_y / h) * (np.maximum(px_x, px_y) > 1)
    if not (out > 0).any():
        return []
    worst = int(np.argmax(out))
    msg = (
        f"{path}: keypoints_gt of video {video_id!r}: {int((out > 0).sum())} visible point(s) "
        f"lie outside the {w}x{h} frame (e.g. x={x[worst]:.1f}, y={y[worst]:.1f} at frame "
        f"{int(frames[worst])})"
    )
    if out[worst] > POINT_MARGIN:
        raise InputError(msg + " (coordinates of another video or resolution?)")
    return [msg]


def check_labels(table: pa.Table, path: Path | str, video_id: str, info: VideoInfo) -> list[str]:
    """Check a labels table (contract: video_id, frame, behavior) against its video.

    ``path`` names the table's source in messages (a file, or what an import reads).

    Returns
    -------
    list of str
        Warnings (a small overhang past the video's end).

    Raises
    ------
    InputError
        A missing column, non-integer or empty frame numbers, empty behaviours, no rows for
        the video, a negative frame, or frames well past the video's end.
    """
    what = "labels"
    _require(table, path, what, ("frame", "behavior"))
    table = _rows_of(table, path, what, video_id)
    frames = _integers(table, "frame", path, what)
    if table.column("behavior").null_count:
        raise InputError(f"{path}: labels column 'behavior' has empty values")
    return _frame_range(frames, info.n_frames, path, what, video_id)


def check_keypoints(table: pa.Table, path: Path | str, video_id: str, info: VideoInfo) -> list[str]:
    """Check a keypoints_gt table (frame, agent, keypoint, x, y, optional visible).

    Frames and coordinates are checked over the visible points (finite x and y, and
    ``visible`` where the column exists): a rectangular table may carry rows without a point.

    Returns
    -------
    list of str
        Warnings (a small overhang in frames or coordinates).

    Raises
    ------
    InputError
        A missing or non-numeric column, no rows for the video, a repeated (frame, agent,
        keypoint), or frames or points well outside the video.
    """
    what = "keypoints_gt"
    _require(table, path, what, ("frame", "agent", "keypoint", "x", "y"))
    table = _rows_of(table, path, what, video_id)
    frames = _integers(table, "frame", path, what)
    x = _numbers(table, "x", path, what)
    y = _numbers(table, "y", path, what)
    keys = pd.DataFrame(
        {
            "frame": frames,
            "agent": table.column("agent").to_pandas().astype(str),
            "keypoint": table.column("keypoint").to_pandas().astype(str),
        }
    )
    dup = keys.duplicated()
    if dup.any():
        r = keys[dup].iloc[0]
        raise InputError(
            f"{path}: keypoints_gt of video {video_id!r} has {int(dup.sum())} repeated row(s), "
            f"e.g. frame {r['frame']}, agent {r['agent']}, keypoint {r['keypoint']!r}"
        )
    seen = np.isfinite(x) & np.isfinite(y)
    if "visible" in table.schema.names:
        vis = table.column("visible").to_pandas().fillna(False).astype(bool).to_numpy()
        seen &= vis
    if frames.size and not seen.any():
        log.warning("%s: keypoints_gt of video %r has no visible point", path, video_id)
    warnings = _frame_range(frames[seen], info.n_frames, path, what, video_id)
    return warnings + _point_range(x[seen], y[seen], frames[seen], info, path, video_id)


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
    table = _read(path, what, cols or None)
    _require(table, path, what, ("frame", "height", "width"))
    table = _rows_of(table, path, what, video_id)
    frames = _integers(table, "frame", path, what)
    uniq, counts = np.unique(frames, return_counts=True)
    if (counts > 1).any():
        raise InputError(
            f"{path}: masks_gt of video {video_id!r} has frame {int(uniq[counts > 1][0])} twice"
        )
    hw = np.stack(
        [
            _integers(table, "height", path, what),
            _integers(table, "width", path, what),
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
    return _frame_range(frames, info.n_frames, path, what, video_id)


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
        warnings += check_labels(_read(video.labels, "labels"), video.labels, video.id, info)
    if video.keypoints_gt is not None:
        table = _read(video.keypoints_gt, "keypoints_gt")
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
