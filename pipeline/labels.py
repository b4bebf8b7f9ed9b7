"""The behaviour-labels contract: its schema, its writer, its reader, its check, its targets.

A video's ``labels`` file holds one row per (frame, behaviour): ``video_id`` str, ``frame``
int32, ``behavior`` str. Frames without a row are :data:`OTHER`; a frame may carry several
behaviours (the classifier then needs ``multilabel: true``). Everything that reads or writes
such a table goes through this module:

* :func:`labels_table` builds one (the importers);
* :func:`check_labels` checks one against its video before anything runs (``bkind run``,
  ``bkind check``, ``bkind import``);
* :func:`read_labels` reads a project video's labels (the classify and evaluate stages);
* :func:`behaviour_vocabulary` and :func:`labels_to_targets` turn them into the classes and
  per-frame targets the classifier trains on and the metrics score.

:data:`RESERVED` names the key columns of the classify stage's probability table, whose other
columns are behaviours: no behaviour may be called so.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline.errors import BkindError
from pipeline.input_tables import (
    CHECK_ROWS,
    ColumnCheck,
    FrameRange,
    InputError,
    VideoRows,
    batches,
    require_columns,
)
from pipeline.store import TableSpec, read_table

if TYPE_CHECKING:
    from pipeline.config import VideoSpec
    from pipeline.video import VideoInfo

LABELS = TableSpec(
    pa.schema([("video_id", pa.string()), ("frame", pa.int32()), ("behavior", pa.string())])
)
"""The behaviour-labels table the importers write."""

OTHER = "other"
"""The behaviour of frames without a label row; excluded from MAP and macro F1."""

RESERVED = ("video_id", "frame", "seed")
"""Columns of the classify table that are not behaviour probabilities."""


def labels_table(video_id: str, frames: np.ndarray, behaviors: Sequence[str]) -> pa.Table:
    """A labels table from parallel arrays of frame indices and behaviour names.

    Rows whose behaviour is :data:`OTHER` are dropped; duplicates are removed; rows are
    sorted by frame and behaviour.
    """
    frames = np.asarray(frames, dtype=np.int64)
    behaviors = np.asarray(behaviors, dtype=object)
    keep = behaviors != OTHER
    pairs = sorted(set(zip(frames[keep].tolist(), behaviors[keep].tolist(), strict=True)))
    return pa.table(
        {
            "video_id": pa.array([video_id] * len(pairs), pa.string()),
            "frame": pa.array([p[0] for p in pairs], pa.int32()),
            "behavior": pa.array([p[1] for p in pairs], pa.string()),
        }
    )


def check_labels(
    table: pa.Table | Iterable[pa.Table], path: Path | str, video_id: str, info: VideoInfo
) -> list[str]:
    """Check a labels table (contract: video_id, frame, behavior) against its video.

    ``path`` names the table's source in messages (a file, or what an import reads).
    ``table`` may be the whole table or its row batches in file order (a file read with
    :func:`pipeline.input_tables.iter_input`); either is checked
    :data:`~pipeline.input_tables.CHECK_ROWS` rows at a time with the verdict of the whole
    table, keeping the extremes of the frames rather than every frame.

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
    videos = VideoRows(path, what, video_id)
    frame = ColumnCheck("frame", path, what, integer=True)
    frames = FrameRange(info.n_frames)
    empty_behaviour = False
    for part in batches(table, CHECK_ROWS):
        require_columns(part, path, what, ("frame", "behavior"))
        part = videos.rows(part)
        # Also an empty batch: a text frame column is an error in a file without rows too.
        values = frame.values(part)
        if values is not None:
            frames.add(values)
        empty_behaviour |= part.column("behavior").null_count > 0
    videos.finish()
    frame.finish()
    if empty_behaviour:
        raise InputError(f"{path}: labels column 'behavior' has empty values")
    return frames.check(path, what, video_id)


def read_labels(video: VideoSpec) -> pd.DataFrame | None:
    """The labels of ``video`` (contract: video_id, frame, behavior) as a DataFrame.

    Rows of other videos in the same file are ignored; a file with rows but none for this
    video is an error (a mislabelled ``labels:`` entry would otherwise read as all 'other').

    Returns
    -------
    pandas.DataFrame or None
        Columns ``frame`` (int64) and ``behavior`` (str); None when the video has no labels.
    """
    if video.labels is None:
        return None
    df = read_table(video.labels).to_pandas()
    missing = {"frame", "behavior"} - set(df.columns)
    if missing:
        raise BkindError(f"{video.labels}: labels lack column(s) {sorted(missing)}")
    if "video_id" in df.columns:
        ids = set(df["video_id"].astype(str))
        df = df[df["video_id"].astype(str) == video.id]
        if df.empty and ids:
            raise BkindError(
                f"{video.labels}: no rows for video {video.id!r} (file has {sorted(ids)[:5]})"
            )
    if df["frame"].isna().any() or df["behavior"].isna().any():
        raise BkindError(f"{video.labels}: labels have empty frame or behavior values")
    frames = df["frame"].to_numpy()
    if not np.all(np.mod(frames, 1) == 0) or (frames < 0).any():
        raise BkindError(f"{video.labels}: frame numbers must be non-negative integers")
    return df.assign(frame=frames.astype(np.int64), behavior=df["behavior"].astype(str))[
        ["frame", "behavior"]
    ]


def behaviour_vocabulary(behaviours: Iterable[str], other: str = OTHER) -> list[str]:
    """Sorted behaviour names, always including ``other``, which comes last.

    Parameters
    ----------
    behaviours
        Behaviour names as they occur in the label files (duplicates allowed).
    other
        Name of the background behaviour.

    Returns
    -------
    list of str
        Unique names, sorted, then ``other``.
    """
    names = sorted({str(b) for b in behaviours} - {other})
    return [*names, other]


def labels_to_targets(
    labels: pd.DataFrame,
    frames: np.ndarray,
    behaviours: Sequence[str],
    *,
    multilabel: bool = False,
    other: str = OTHER,
    source: str = "labels",
) -> np.ndarray:
    """Per-frame targets of one video from a labels table (contract: frame, behavior).

    Parameters
    ----------
    labels
        Rows of one video with columns ``frame`` and ``behavior``; frames without a row are
        ``other``.
    frames
        The frame numbers to produce targets for (e.g. the features table's frames).
    behaviours
        The vocabulary; a label outside it is an error.
    multilabel
        False: one class index per frame (several rows for one frame are an error).
        True: a multi-hot matrix; ``other`` is set where no other behaviour is.
    other
        Name of the background behaviour (must be in ``behaviours``).
    source
        Name of the labels file, used in error messages.

    Returns
    -------
    numpy.ndarray
        ``(n,)`` int64 class indices, or ``(n, C)`` float32 multi-hot when ``multilabel``.
    """
    index = {b: i for i, b in enumerate(behaviours)}
    if other not in index:
        raise ValueError(f"behaviour vocabulary must contain {other!r}")
    frames = np.asarray(frames)
    position = pd.Series(np.arange(len(frames)), index=frames)
    if position.index.has_duplicates:
        raise BkindError(f"{source}: duplicate frame numbers in the frames to label")
    unknown = set(labels["behavior"].astype(str)) - set(index)
    if unknown:
        raise BkindError(f"{source}: behaviours not in the vocabulary: {sorted(unknown)}")
    rows = labels[labels["frame"].isin(position.index)]
    pos = position.loc[rows["frame"].to_numpy()].to_numpy()
    cls = rows["behavior"].astype(str).map(index).to_numpy()
    if multilabel:
        out = np.zeros((len(frames), len(behaviours)), dtype=np.float32)
        out[pos, cls] = 1.0
        out[out.sum(axis=1) == 0, index[other]] = 1.0
        return out
    dup = rows["frame"][rows["frame"].duplicated()]
    if len(dup):
        raise BkindError(
            f"{source}: frame {int(dup.iloc[0])} has several behaviour rows; "
            "use multilabel: true for overlapping behaviours"
        )
    out = np.full(len(frames), index[other], dtype=np.int64)
    out[pos] = cls
    return out
