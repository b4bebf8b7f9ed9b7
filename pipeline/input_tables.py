"""The checks every side-input table shares: reading the file, its columns, its rows, its frames.

A project's side inputs (:mod:`pipeline.labels`, :mod:`pipeline.keypoints_gt`, the masks_gt of
:mod:`pipeline.inputs`) are Parquet tables that a user or an importer writes. Their validators
read them in row batches with :func:`iter_input` (or slice a table in memory with
:func:`batches`), require columns with :func:`require_columns`, take the rows of one video
with :class:`VideoRows`, read frame numbers and coordinates with :class:`ColumnCheck`, find
repeated rows with :class:`RepeatedRows` and check frame numbers against the video with
:class:`FrameRange` (:func:`check_frame_range`). What they keep does not grow with the video
(but for a bit per point and the rows of a table that does not fit it), and every verdict is
the whole table's, whatever the batch size. Every error is an :class:`InputError` that names
the file, the table (``what``: ``labels``, ``keypoints_gt``, ``masks_gt``), the video, the
column and the numbers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.errors import BkindError

CHECK_ROWS = 8_192
"""Rows per batch when a side input is checked in batches (:func:`iter_input`).

Small: a batch's decoded columns and the check's arrays of it are what the check's peak
grows by, and Arrow's allocator keeps the larger blocks of big batches (the whole input
check's peak on an hour of video over 3,000 frames': 63 MB with 262,144 rows, 11 MB with
8,192), at about the same speed."""


class InputError(BkindError):
    """A labels, keypoints_gt or masks_gt file does not fit its contract or its video."""


def overhang_tolerance(n_frames: int) -> int:
    """Frames past the video's end that are a warning rather than an error (1%, at least 2)."""
    return max(2, n_frames // 100)


def require_columns(table: pa.Table, path: Path | str, what: str, columns: Sequence[str]) -> None:
    """An error naming the columns of ``columns`` that ``table`` lacks, if any."""
    missing = [c for c in columns if c not in table.schema.names]
    if missing:
        raise InputError(
            f"{path}: {what} has no column {', '.join(repr(c) for c in missing)} "
            f"(needs {', '.join(columns)})"
        )


def _type_name(t: pa.DataType) -> str:
    return "text" if pa.types.is_string(t) or pa.types.is_large_string(t) else str(t)


class ColumnCheck:
    """The check of one numeric column over a table's row batches, as on the whole column.

    :meth:`values` gives a batch's values, or None once the column has a problem; the problem
    is raised by :meth:`finish`, after every batch, so that the message is the whole column's
    (every empty value counted, the first non-integer value in file order) and a later batch's
    problem of this column still comes before the problems of the columns checked after it.
    ``integer``: the column holds frame numbers (no empty values, integer values), else pixels.
    """

    def __init__(self, column: str, path: Path | str, what: str, integer: bool):
        self.column, self.path, self.what, self.integer = column, path, what, integer
        self.wrong_type: str | None = None  # the column's type when it is not numeric
        self.example: object = None  # its first value that is not empty
        self.empty = 0
        self.fraction: np.generic | None = None  # the first non-integer value

    def values(self, table: pa.Table) -> np.ndarray | None:
        """The batch's values (int64 or float64; nulls as NaN), None once there is a problem."""
        col = table.column(self.column)
        if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
            self.wrong_type = _type_name(col.type)
            if self.example is None:
                self.example = next((v for v in col.to_pylist() if v is not None), None)
            return None
        if not self.integer:
            return col.to_numpy(zero_copy_only=False).astype(np.float64)
        self.empty += col.null_count
        if self.empty:
            return None
        values = col.to_numpy(zero_copy_only=False)
        if pa.types.is_floating(col.type) and self.fraction is None:
            bad = ~np.isfinite(values) | (np.mod(values, 1) != 0)
            if bad.any():
                self.fraction = values[bad][0]
        return None if self.fraction is not None else values.astype(np.int64)

    def finish(self) -> None:
        """An error for the column's problem, if it had one."""
        where = f"{self.path}: {self.what} column {self.column!r}"
        if self.wrong_type is not None:
            holds = "integer frame numbers" if self.integer else "numbers (pixels)"
            raise InputError(
                f"{where} holds {self.wrong_type} values (e.g. {self.example!r}); "
                f"it must hold {holds}"
            )
        if self.empty:
            raise InputError(f"{where} has {self.empty} empty value(s)")
        if self.fraction is not None:
            raise InputError(
                f"{where} holds a non-integer value {self.fraction!r}; "
                "it must hold integer frame numbers"
            )


class VideoRows:
    """The rows of one video in a table read batch by batch.

    :meth:`rows` filters each batch; :meth:`finish` raises when the table had rows but none of
    the video (a mislabelled entry, not "no labels").
    """

    def __init__(self, path: Path | str, what: str, video_id: str):
        self.path, self.what, self.video_id = path, what, video_id
        self.seen = self.kept = 0
        self.ids: set[str] = set()

    def rows(self, table: pa.Table) -> pa.Table:
        """The rows of the video in one batch (all of them without a ``video_id`` column)."""
        self.seen += table.num_rows
        if "video_id" not in table.schema.names:
            self.kept += table.num_rows
            return table
        # Arrow compute, not numpy: an hour of keypoints is millions of ids, as Python
        # strings a few hundred megabytes.
        ids = table.column("video_id").cast(pa.string())
        keep = pc.fill_null(pc.equal(ids, self.video_id), False)
        n = int(pc.sum(keep).as_py() or 0)
        self.kept += n
        if n == 0:
            self.ids.update(str(i) for i in pc.unique(ids).to_pylist())
        return table if n == table.num_rows else table.filter(keep)

    def finish(self) -> None:
        """An error if the table had rows and none was the video's."""
        if self.seen and not self.kept:
            raise InputError(
                f"{self.path}: {self.what} has no rows for video {self.video_id!r} "
                f"(file has {sorted(self.ids)[:5]})"
            )


def iter_input(
    path: Path, what: str, columns: Sequence[str] | None = None, batch_rows: int = CHECK_ROWS
) -> Iterator[pa.Table]:
    """The Parquet table at ``path`` (only ``columns``, if given) in row batches, file order.

    An empty file gives one empty batch.

    The file is opened when this is called, so a missing or unreadable file fails here.
    """
    if not path.is_file():
        raise InputError(f"{path}: {what} file does not exist")
    try:
        file = pq.ParquetFile(path, pre_buffer=False)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: {what} is not a readable Parquet file ({exc})") from exc
    return _input_batches(file, path, what, list(columns) if columns else None, batch_rows)


def _input_batches(
    file: pq.ParquetFile, path: Path, what: str, columns: list[str] | None, batch_rows: int
) -> Iterator[pa.Table]:
    empty = True
    try:
        # One thread: the columns decoded in parallel cost each thread's allocator blocks
        # (18 MB more on an hour of video, 5 MB on 3,000 frames) for a small part of the time.
        for batch in file.iter_batches(batch_size=batch_rows, columns=columns, use_threads=False):
            empty = False
            yield pa.Table.from_batches([batch])
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: {what} is not a readable Parquet file ({exc})") from exc
    if empty:
        schema = file.schema_arrow
        yield schema.empty_table().select(columns) if columns else schema.empty_table()


def batches(table: pa.Table | Iterable[pa.Table], rows: int) -> Iterator[pa.Table]:
    """A whole table in slices of ``rows`` rows (an empty table once), or the batches given."""
    if not isinstance(table, pa.Table):
        yield from table
        return
    for start in range(0, max(table.num_rows, 1), rows):
        yield table.slice(start, rows)


def check_frame_range(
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


class FrameRange:
    """What :func:`check_frame_range` needs of a table's frame numbers, batch by batch.

    The lowest and highest frame and the distinct frames past the video's end, not every
    frame: the check of an hour of rows keeps a few numbers (and, for a table of another
    video, its frames past this one's end).
    """

    def __init__(self, n_frames: int):
        self.n_frames = n_frames
        self.lo, self.hi = math.inf, -math.inf
        self.beyond = np.zeros(0, np.int64)

    def add(self, frames: np.ndarray) -> None:
        """Take one batch's frame numbers."""
        if not len(frames):
            return
        self.lo, self.hi = min(self.lo, int(frames.min())), max(self.hi, int(frames.max()))
        if self.n_frames > 0:
            self.beyond = np.union1d(self.beyond, frames[frames >= self.n_frames])

    def check(self, path: Path | str, what: str, video_id: str) -> list[str]:
        """:func:`check_frame_range` on the frames taken."""
        if self.lo > self.hi:
            return []
        frames = np.concatenate([np.array([self.lo, self.hi], np.int64), self.beyond])
        return check_frame_range(frames, self.n_frames, path, what, video_id)


GRID_PAIRS = 1_024
"""The (agent, keypoint) pairs, in order of appearance, whose frames :class:`RepeatedRows`
tracks in a bitmap (a row of it, 14 KB for an hour at 30 fps, for each pair seen); rows of
further pairs, as of a table whose keypoint names are not a fixed set, by their keys."""


class RepeatedRows:
    """Which rows of a table repeat an earlier row's (frame, pair), over its batches in any order.

    A bit per frame and pair (one bit a point of a rectangular keypoints table) for the frames
    a valid table has (0 to the video's end plus :func:`overhang_tolerance`) and the first
    :data:`GRID_PAIRS` pairs; the rows of other frames or pairs (a table of another video, or
    one no importer writes) by their 64-bit keys. Neither needs the rows to come in frame
    order, so an unsorted table gets the same verdict as a sorted one. ``n_frames`` <= 0 (an
    unknown frame count): every row by its key.
    """

    def __init__(self, n_frames: int):
        self.span = n_frames + overhang_tolerance(n_frames) + 1 if n_frames > 0 else 0
        self.rows: dict[int, int] = {}  # pair -> its row of the bitmap
        self.seen = np.zeros((0, (self.span + 7) // 8), np.uint8)
        self.keys = np.zeros(0, np.int64)  # the others' keys, sorted

    def _rows(self, pairs: np.ndarray) -> np.ndarray:
        """The bitmap row of each pair (-1: tracked by key); new pairs get rows."""
        uniq, inverse = np.unique(pairs, return_inverse=True)
        for p in uniq.tolist():
            if p not in self.rows and len(self.rows) < GRID_PAIRS:
                self.rows[p] = len(self.rows)
        if len(self.rows) > len(self.seen):
            grow = np.zeros((len(self.rows) - len(self.seen), self.seen.shape[1]), np.uint8)
            self.seen = np.concatenate([self.seen, grow])
        return np.array([self.rows.get(p, -1) for p in uniq.tolist()], np.int64)[inverse]

    def add(self, frames: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """Mark one batch's rows seen; True where a row repeats an earlier row's (frame, pair).

        ``pairs`` are non-negative and below 2**32 (the key is ``frame << 32 | pair``).
        """
        keys = (frames << 32) | pairs
        # In the batch: every row after the first of its key (np.unique's index is the first).
        repeat = np.ones(len(keys), bool)
        repeat[np.unique(keys, return_index=True)[1]] = False
        row = self._rows(pairs)
        on = (row >= 0) & (frames >= 0) & (frames < self.span)
        f, r = frames[on], row[on]
        byte, bit = f >> 3, np.left_shift(1, f & 7).astype(np.uint8)
        repeat[on] |= (self.seen[r, byte] & bit) != 0
        np.bitwise_or.at(self.seen, (r, byte), bit)
        off = keys[~on]
        if len(off):
            repeat[~on] |= np.isin(off, self.keys)
            self.keys = np.union1d(self.keys, off)
        return repeat
