"""The feature matrix a behaviour classifier sees: selected columns on contiguous frames.

Shared by the ``classify`` stage (training) and the ``predict`` stage (applying the trained
classifiers), so that both read a video's ``features`` table into the same matrix: classify
reads it whole (:func:`feature_matrix`), predict in batches (:func:`frame_span`, then
:func:`feature_chunks`), with the same checks, errors and gap warning.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.errors import BkindError

logger = logging.getLogger(__name__)


def feature_columns(columns: list[str], selection: str | Sequence[str], source: str) -> list[str]:
    """The feature columns of a features table, filtered by ``selection`` (see the config)."""
    cols = [c for c in columns if c not in ("video_id", "frame")]
    if selection != "all":
        cols = [c for c in cols if c.startswith(tuple(selection))]
        if not cols:
            raise BkindError(f"{source}: no feature column starts with any of {list(selection)}")
    if not cols:
        raise BkindError(f"{source}: features table has no feature column")
    return cols


def contiguous(frames: np.ndarray, values: np.ndarray, source: str):
    """Rows on the full frame range ``min..max`` (NaN for gaps) and the rows that were given.

    Windows are taken in row space, so a gap in the frame numbers would silently shift time.
    """
    if len(frames) == 0:
        raise BkindError(_NO_ROWS.format(source))
    if np.any(np.diff(frames) <= 0):
        raise BkindError(_DUPLICATES.format(source))
    full = np.arange(frames[0], frames[-1] + 1)
    if len(full) == len(frames):
        return full, values, np.arange(len(frames))
    logger.warning(_GAPS, source, len(full) - len(frames))
    rows = frames - frames[0]
    return full, _on_range(rows, values, len(full)), rows


_NO_ROWS = "{}: features table has no rows"
_DUPLICATES = "{}: duplicate frame numbers in the features table"
_GAPS = "%s: %d frames missing from the features; treated as NaN"


def _on_range(rows: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``values`` placed at ``rows`` of ``n`` NaN rows (float32)."""
    out = np.full((n, values.shape[1]), np.nan, dtype=np.float32)
    out[rows] = values
    return out


@dataclass(frozen=True)
class FrameSpan:
    """The frame numbers of a features table: first, last and how many rows."""

    first: int
    last: int
    count: int


def frame_span(frames: Iterable[np.ndarray], source: str) -> FrameSpan | None:
    """The frame numbers of a features table read in batches, checked as :func:`contiguous` does.

    ``frames``: the table's ``frame`` column in batches, in file order. The checks, errors
    and gap warning are :func:`contiguous`'s, for a table in frame order. ``None`` when the
    frames are out of order (possible only for a table not written by the features stage):
    a table must then be read whole to be sorted, as :func:`feature_matrix` does, whose
    checks then apply.
    """
    first = last = None
    count = 0
    for batch in frames:
        if len(batch) == 0:
            continue
        step = np.diff(batch) if last is None else np.diff(batch, prepend=last)
        if np.any(step < 0):
            return None
        if np.any(step == 0):
            raise BkindError(_DUPLICATES.format(source))
        first = int(batch[0]) if first is None else first
        last, count = int(batch[-1]), count + len(batch)
    if first is None:
        raise BkindError(_NO_ROWS.format(source))
    if last - first + 1 > count:
        logger.warning(_GAPS, source, last - first + 1 - count)
    return FrameSpan(first, last, count)


def feature_chunks(
    tables: Iterable[pd.DataFrame], columns: list[str], first: int, source: str
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """A features table in frame order, batch by batch, as :func:`feature_matrix` sees it.

    ``tables``: the table's batches in file order, with ``frame`` and ``columns``; ``first``:
    its first frame (:func:`frame_span`). Yields ``(frames, rows)`` per batch: the batch's
    frame numbers (int64) and the rows of the contiguous matrix from the previous batch's
    last frame on to this batch's last (float32, NaN rows for the frames missing), so the
    rows of all batches, joined, are :attr:`VideoFeatures.values`.
    """
    start = first  # the frame of the next row
    for df in tables:
        frames = df["frame"].to_numpy(np.int64)
        if len(frames) == 0:
            continue
        if frames[0] < start or np.any(np.diff(frames) <= 0):
            raise BkindError(f"{source}: frames not in increasing order (did the file change?)")
        values = df[columns].to_numpy(np.float32)
        n = int(frames[-1]) - start + 1
        yield frames, values if n == len(frames) else _on_range(frames - start, values, n)
        start = int(frames[-1]) + 1


@dataclass
class VideoFeatures:
    """One video's feature matrix as the classifiers see it (see :func:`feature_matrix`).

    Attributes
    ----------
    columns
        The feature columns, in table order.
    full
        Every frame number from the first to the last feature row.
    values
        ``(len(full), len(columns))`` float32, NaN rows where the features table has a gap.
    rows
        Row of ``values`` of each features-table row (``frames - frames[0]``).
    frames
        The features table's frame numbers, sorted: the rows a prediction table has.
    source
        The features file, for messages.
    """

    columns: list[str]
    full: np.ndarray
    values: np.ndarray
    rows: np.ndarray
    frames: np.ndarray
    source: str


def feature_matrix(
    table: pd.DataFrame, selection: str | Sequence[str], source: str
) -> VideoFeatures:
    """One video's features table as the classifiers see it, for training or predicting.

    The columns are filtered by ``selection`` (:func:`feature_columns`) and the frames made
    contiguous (:func:`contiguous`), so ``classify`` and ``predict`` see exactly the same
    matrix of a video.
    """
    df = table.sort_values("frame")
    columns = feature_columns(list(df.columns), selection, source)
    frames = df["frame"].to_numpy(np.int64)
    full, values, rows = contiguous(frames, df[columns].to_numpy(np.float32), source)
    return VideoFeatures(columns, full, values, rows, frames, source)
