"""The feature matrix a behaviour classifier sees: selected columns on contiguous frames.

Shared by the ``classify`` stage (training) and the ``predict`` stage (applying the trained
classifiers), so that both read a video's ``features`` table into the same matrix.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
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
        raise BkindError(f"{source}: features table has no rows")
    if np.any(np.diff(frames) <= 0):
        raise BkindError(f"{source}: duplicate frame numbers in the features table")
    full = np.arange(frames[0], frames[-1] + 1)
    if len(full) == len(frames):
        return full, values, np.arange(len(frames))
    logger.warning(
        "%s: %d frames missing from the features; treated as NaN", source, len(full) - len(frames)
    )
    out = np.full((len(full), values.shape[1]), np.nan, dtype=np.float32)
    rows = frames - frames[0]
    out[rows] = values
    return full, out, rows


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
