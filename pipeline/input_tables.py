"""The checks every side-input table shares: reading the file, its columns, its rows, its frames.

A project's side inputs (:mod:`pipeline.labels`, :mod:`pipeline.keypoints_gt`, the masks_gt of
:mod:`pipeline.inputs`) are Parquet tables that a user or an importer writes. Their validators
read them with :func:`read_input`, require columns with :func:`require_columns`, take the
rows of one video with :func:`rows_of_video`, read frame numbers and coordinates with
:func:`integer_column` and :func:`number_column`, and check frame numbers against the video
with :func:`check_frame_range`. Every error is an :class:`InputError` that names the file,
the table (``what``: ``labels``, ``keypoints_gt``, ``masks_gt``), the video, the column and the
numbers.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.errors import BkindError

CHECK_ROWS = 262_144
"""Rows per batch when a side input is checked in batches (:func:`iter_input`)."""


class InputError(BkindError):
    """A labels, keypoints_gt or masks_gt file does not fit its contract or its video."""


def overhang_tolerance(n_frames: int) -> int:
    """Frames past the video's end that are a warning rather than an error (1%, at least 2)."""
    return max(2, n_frames // 100)


def read_input(path: Path, what: str, columns: Sequence[str] | None = None) -> pa.Table:
    """The Parquet table at ``path`` (only ``columns``, if given); an error if it cannot be read."""
    if not path.is_file():
        raise InputError(f"{path}: {what} file does not exist")
    try:
        return pq.read_table(path, columns=list(columns) if columns else None)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: {what} is not a readable Parquet file ({exc})") from exc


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


def integer_column(table: pa.Table, column: str, path: Path | str, what: str) -> np.ndarray:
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


def number_column(table: pa.Table, column: str, path: Path | str, what: str) -> np.ndarray:
    """The values of a numeric column as float64 (nulls as NaN)."""
    col = _numeric_column(table, column, path, what, "numbers (pixels)")
    return col.to_numpy(zero_copy_only=False).astype(np.float64)


class VideoRows:
    """The rows of one video in a table read batch by batch (see :func:`rows_of_video`).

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


def rows_of_video(table: pa.Table, path: Path | str, what: str, video_id: str) -> pa.Table:
    """The rows of ``video_id`` when the table has a ``video_id`` column (else all of them)."""
    videos = VideoRows(path, what, video_id)
    table = videos.rows(table)
    videos.finish()
    return table


def iter_input(
    path: Path, what: str, columns: Sequence[str] | None = None, batch_rows: int = CHECK_ROWS
) -> Iterator[pa.Table]:
    """:func:`read_input` in row batches, file order (an empty file: one empty batch).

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
        for batch in file.iter_batches(batch_size=batch_rows, columns=columns):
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
