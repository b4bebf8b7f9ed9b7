"""The ground-truth keypoints contract: its schema, its reader and its check against the video.

A video's ``keypoints_gt`` file holds one row per frame x agent x keypoint: ``video_id`` str,
``frame`` int32, ``agent`` (int 1..N as the importers write it, or str), ``keypoint`` str,
``x`` ``y`` float32 pixels of the video frame, and optionally ``visible`` bool. The importers
write it *rectangular* (NaN coordinates and ``visible = False`` where the source has no
point). Everything that reads or checks such a table goes through this module:

* :func:`check_keypoints` checks one against its video before anything runs (``bkind run``,
  ``bkind check``, ``bkind import``);
* :func:`read_keypoints_gt` reads a project video's rows (the features stage with
  ``source: gt``, the evaluate stage's keypoint regression);
* :data:`POINT_COLUMNS` are the columns every consumer of the points needs
  (:func:`evaluation.identity.keypoints_gt_points` too).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import BkindError
from pipeline.input_tables import (
    InputError,
    check_frame_range,
    integer_column,
    number_column,
    require_columns,
    rows_of_video,
)
from pipeline.store import TableSpec

if TYPE_CHECKING:
    from pipeline.video import VideoInfo

log = logging.getLogger(__name__)

KEYPOINTS_GT = TableSpec(
    pa.schema(
        [
            ("video_id", pa.string()),
            ("frame", pa.int32()),
            ("agent", pa.int16()),
            ("keypoint", pa.string()),
            ("x", pa.float32()),
            ("y", pa.float32()),
            ("visible", pa.bool_()),
        ]
    )
)
"""The keypoints_gt table the importers write (agent as int 1..N)."""

POINT_COLUMNS = ("frame", "agent", "keypoint", "x", "y")
"""The columns that place a point: which frame, which animal, which body part, where."""

COLUMNS = ("video_id", *POINT_COLUMNS)
"""The columns :func:`read_keypoints_gt` requires (``visible`` is optional)."""

POINT_MARGIN = 0.1
"""Visible points more than one pixel, and up to this fraction of the frame's width (height),
outside it are a warning (a body part at the edge of the view); further out they are an error
(another video's or another resolution's coordinates)."""


class KeypointsGTError(BkindError):
    """A ground-truth keypoints table cannot be used (the message names file and column)."""


def read_keypoints_gt(path: Path, video_id: str) -> pd.DataFrame:
    """The rows of ``video_id`` in the keypoints_gt file at ``path``, every column.

    Raises
    ------
    KeypointsGTError
        The file is missing or not readable Parquet, lacks one of :data:`COLUMNS`, or has
        no row of the video.
    """
    if not path.is_file():
        raise KeypointsGTError(f"{path}: keypoints_gt file does not exist")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise KeypointsGTError(f"{path}: not a readable Parquet file ({exc})") from exc
    for c in COLUMNS:
        if c not in table.schema.names:
            raise KeypointsGTError(
                f"{path}: keypoints_gt has no column {c!r} (needs {', '.join(COLUMNS)})"
            )
    df = table.to_pandas()
    df = df[df["video_id"].astype(str) == video_id]
    if df.empty:
        raise KeypointsGTError(f"{path}: keypoints_gt has no rows with video_id {video_id!r}")
    return df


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
    require_columns(table, path, what, POINT_COLUMNS)
    table = rows_of_video(table, path, what, video_id)
    frames = integer_column(table, "frame", path, what)
    x = number_column(table, "x", path, what)
    y = number_column(table, "y", path, what)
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
    warnings = check_frame_range(frames[seen], info.n_frames, path, what, video_id)
    return warnings + _point_range(x[seen], y[seen], frames[seen], info, path, video_id)
