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
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.errors import BkindError
from pipeline.input_tables import (
    CHECK_ROWS,
    ColumnCheck,
    FrameRange,
    InputError,
    RepeatedRows,
    VideoRows,
    batches,
    require_columns,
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


class _KeypointsCheck:
    """What :func:`check_keypoints` accumulates over a table's row batches.

    Running counts, extremes, the frames past the video's end and a bit per point for the
    repeated-row check (:class:`~pipeline.input_tables.RepeatedRows`), so the check's memory
    hardly grows with the video. A column's problem is raised after the last batch
    (:class:`~pipeline.input_tables.ColumnCheck`), so the verdict does not depend on the
    batch size.
    """

    def __init__(self, path: Path | str, video_id: str, info: VideoInfo):
        self.path, self.video_id, self.info = path, video_id, info
        what = "keypoints_gt"
        self.columns = {
            "frame": ColumnCheck("frame", path, what, integer=True),
            "x": ColumnCheck("x", path, what, integer=False),
            "y": ColumnCheck("y", path, what, integer=False),
        }
        self.codes: dict[str, dict[str, int]] = {"agent": {}, "keypoint": {}}
        self.repeats = RepeatedRows(info.n_frames)
        self.repeated = 0
        self.first_repeat = 0  # the key of the first repeated row in file order
        self.rows = self.visible = 0
        self.frames = FrameRange(info.n_frames)  # of the visible points
        self.outside = 0  # visible points outside the frame
        self.worst = (0.0, 0.0, 0.0, 0)  # (how far out, x, y, frame) of the farthest

    def _code(self, table: pa.Table, column: str) -> np.ndarray:
        """Codes of a column's values as text, the same value the same code in every batch.

        An empty value is a value of its own (``None`` in messages), as it was one text value
        when the check compared the columns as pandas strings.
        """
        # Encoded first, then only the few distinct values cast to text; values with the same
        # text get the same code through ``known``.
        values = table.column(column)
        encoded = pc.dictionary_encode(values, null_encoding="encode").combine_chunks()
        known = self.codes[column]
        text = encoded.dictionary.cast(pa.string()).to_pylist()
        lut = np.array([known.setdefault(str(v), len(known)) for v in text], np.int64)
        return lut[encoded.indices.to_numpy()]

    def add(self, table: pa.Table) -> None:
        """Check one batch of the video's rows."""
        frames, x, y = (c.values(table) for c in self.columns.values())
        if frames is None or x is None or y is None:
            return  # a column's problem, which result() raises
        # (agent, keypoint) in one integer (up to 65,536 agent and keypoint names).
        pairs = (self._code(table, "agent") << 16) | self._code(table, "keypoint")
        repeat = self.repeats.add(frames, pairs)
        if repeat.any():
            if not self.repeated:
                i = int(np.argmax(repeat))
                self.first_repeat = (int(frames[i]) << 32) | int(pairs[i])
            self.repeated += int(repeat.sum())
        self.rows += len(frames)
        seen = np.isfinite(x) & np.isfinite(y)
        if "visible" in table.schema.names:
            visible = pc.fill_null(table.column("visible").cast(pa.bool_()), False)
            seen &= visible.to_numpy(zero_copy_only=False)
        frames, x, y = frames[seen], x[seen], y[seen]
        if not len(frames):
            return
        self.visible += len(frames)
        self.frames.add(frames)
        w, h = self.info.width, self.info.height
        # Pixels outside the frame; up to one pixel is the slack of pixel-centre conventions.
        px_x, px_y = np.maximum(-x, x - w), np.maximum(-y, y - h)
        out = np.maximum(px_x / w, px_y / h) * (np.maximum(px_x, px_y) > 1)
        self.outside += int((out > 0).sum())
        i = int(np.argmax(out))
        if out[i] > self.worst[0]:
            self.worst = (float(out[i]), float(x[i]), float(y[i]), int(frames[i]))

    def result(self) -> list[str]:
        """Raise for a column's problem, a repeated row or points well outside; else warnings."""
        for column in self.columns.values():
            column.finish()
        self._check_repeats()
        if self.rows and not self.visible:
            log.warning(
                "%s: keypoints_gt of video %r has no visible point", self.path, self.video_id
            )
        return self.frames.check(self.path, "keypoints_gt", self.video_id) + self._point_range()

    def _check_repeats(self) -> None:
        if not self.repeated:
            return
        k = self.first_repeat
        names = {c: {v: n for n, v in m.items()} for c, m in self.codes.items()}
        raise InputError(
            f"{self.path}: keypoints_gt of video {self.video_id!r} has {self.repeated} "
            f"repeated row(s), e.g. frame {k >> 32}, agent {names['agent'][(k >> 16) & 0xFFFF]}, "
            f"keypoint {names['keypoint'][k & 0xFFFF]!r}"
        )

    def _point_range(self) -> list[str]:
        """Warnings for visible points just outside the frame; an error for points far out."""
        out, x, y, frame = self.worst
        if not self.outside:
            return []
        msg = (
            f"{self.path}: keypoints_gt of video {self.video_id!r}: {self.outside} visible "
            f"point(s) lie outside the {self.info.width}x{self.info.height} frame (e.g. "
            f"x={x:.1f}, y={y:.1f} at frame {frame})"
        )
        if out > POINT_MARGIN:
            raise InputError(msg + " (coordinates of another video or resolution?)")
        return [msg]


def check_keypoints(
    table: pa.Table | Iterable[pa.Table], path: Path | str, video_id: str, info: VideoInfo
) -> list[str]:
    """Check a keypoints_gt table (frame, agent, keypoint, x, y, optional visible).

    Frames and coordinates are checked over the visible points (finite x and y, and
    ``visible`` where the column exists): a rectangular table may carry rows without a point.
    ``table`` may be the whole table or its row batches in file order (a file read with
    :func:`pipeline.input_tables.iter_input`); either is checked
    :data:`~pipeline.input_tables.CHECK_ROWS` rows at a time, so an hour of points does not
    need a frame of Python objects.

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
    check = _KeypointsCheck(path, video_id, info)
    videos = VideoRows(path, what, video_id)
    for part in batches(table, CHECK_ROWS):
        require_columns(part, path, what, POINT_COLUMNS)
        part = videos.rows(part)
        if part.num_rows:
            check.add(part)
    videos.finish()
    return check.result()
