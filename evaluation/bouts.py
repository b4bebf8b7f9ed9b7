"""Behaviour bouts: runs of frames of one behaviour, their scores and temporal post-processing.

A bout is a maximal run of consecutive frames with the same behaviour (the background
behaviour ``other`` makes no bouts). Bout-level scores count whole events, as a person reading
an ethogram does: a true bout is **found** when at least half of its frames are predicted as
its behaviour, and a predicted bout is **correct** when at least half of its frames truly are
its behaviour (otherwise it is **false**). Bout precision is correct / predicted, bout recall
found / true, and bout F1 their harmonic mean.

Post-processing of per-frame probabilities before the hard decision: :func:`smooth` (a centred
moving average over a window of frames) and :func:`drop_short_bouts` (a bout shorter than a
minimum length takes the behaviour of the bout before it, or after it at the start).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from pipeline.labels import OTHER

BOUT_COLUMNS = ("video_id", "behaviour", "start", "stop", "mean_probability")
SCORE_COLUMNS = (
    "behaviour",
    "true_bouts",
    "found",
    "missed",
    "predicted_bouts",
    "false",
    "precision",
    "recall",
    "F1",
)


def runs(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Maximal runs of equal values: ``(value, start, stop)`` arrays, ``stop`` exclusive."""
    classes = np.asarray(classes)
    if len(classes) == 0:
        empty = np.zeros(0, np.int64)
        return classes[:0], empty, empty
    change = np.flatnonzero(classes[1:] != classes[:-1]) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [len(classes)]])
    return classes[starts], starts, stops


def smooth(probs: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of ``(n, C)`` probabilities over ``window`` frames (cut at ends).

    ``window`` <= 1 returns the probabilities unchanged. Rows still sum to 1 when they did.
    """
    if window <= 1 or len(probs) == 0:
        return probs
    half = window // 2
    c = np.concatenate([np.zeros((1, probs.shape[1])), np.cumsum(probs, axis=0, dtype=np.float64)])
    t = np.arange(len(probs))
    lo, hi = np.maximum(t - half, 0), np.minimum(t + half + 1, len(probs))
    return ((c[hi] - c[lo]) / (hi - lo)[:, None]).astype(probs.dtype)


def drop_short_bouts(classes: np.ndarray, min_length: int) -> np.ndarray:
    """Give every bout shorter than ``min_length`` frames the behaviour of the bout before it.

    One pass from the start (a short first bout takes the behaviour of the first long enough
    bout after it), so the result does not depend on anything but the sequence itself.
    """
    classes = np.asarray(classes).copy()
    if min_length <= 1 or len(classes) == 0:
        return classes
    values, starts, stops = runs(classes)
    long_enough = (stops - starts) >= min_length
    if not long_enough.any():
        return classes
    previous = values[np.argmax(long_enough)]  # the first long bout's behaviour
    for v, a, b, ok in zip(values, starts, stops, long_enough, strict=True):
        if ok:
            previous = v
        else:
            classes[a:b] = previous
    return classes


def bouts_frame(
    video_id: str,
    frames: np.ndarray,
    classes: np.ndarray,
    probs: np.ndarray,
    behaviours: Sequence[str],
    other: str = OTHER,
) -> pd.DataFrame:
    """The bouts of one video's hard predictions as a table (BORIS / SimBA style).

    ``start`` is the first frame of a bout and ``stop`` one past its last (file frame
    numbers from ``frames``); ``mean_probability`` is the mean probability of the bout's
    behaviour over its frames.
    """
    values, starts, stops = runs(classes)
    rows = []
    for v, a, b in zip(values, starts, stops, strict=True):
        name = behaviours[int(v)]
        if name == other:
            continue
        rows.append(
            (video_id, name, int(frames[a]), int(frames[b - 1]) + 1, float(probs[a:b, v].mean()))
        )
    return pd.DataFrame(rows, columns=list(BOUT_COLUMNS)).astype(
        {"start": "int64", "stop": "int64", "mean_probability": "float64"}
    )


def bout_scores(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    behaviours: Sequence[str],
    other: str = OTHER,
    min_overlap: float = 0.5,
) -> pd.DataFrame:
    """Bout-level scores per behaviour over several videos' ``(true, predicted)`` classes.

    Returns one row per behaviour (``other`` excluded) with the columns of
    :data:`SCORE_COLUMNS`; precision, recall and F1 are NaN where they have no denominator
    (no predicted or no true bout), F1 is 0 when both precision and recall are 0.
    """
    counts = {b: np.zeros(4, np.int64) for b in behaviours if b != other}
    for y_true, y_pred in pairs:
        y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
        if y_true.shape != y_pred.shape:
            raise ValueError(
                f"true and predicted classes differ in length: {y_true.shape} {y_pred.shape}"
            )
        for name, c in counts.items():
            k = behaviours.index(name)
            truth, pred = y_true == k, y_pred == k
            for mask, other_mask, slot in ((truth, pred, 0), (pred, truth, 2)):
                values, starts, stops = runs(mask)
                for is_bout, a, b in zip(values, starts, stops, strict=True):
                    if not is_bout:
                        continue
                    hit = other_mask[a:b].sum() >= min_overlap * (b - a)
                    c[slot] += 1  # true bouts (slot 0) or predicted bouts (slot 2)
                    c[slot + 1] += int(hit)  # found, or correct
    rows = []
    for name, (n_true, found, n_pred, correct) in counts.items():
        precision = correct / n_pred if n_pred else np.nan
        recall = found / n_true if n_true else np.nan
        if np.isnan(precision) or np.isnan(recall):
            f1 = np.nan
        elif precision + recall == 0:
            f1 = 0.0
        else:
            f1 = 2 * precision * recall / (precision + recall)
        rows.append(
            (name, n_true, found, n_true - found, n_pred, n_pred - correct, precision, recall, f1)
        )
    return pd.DataFrame(rows, columns=list(SCORE_COLUMNS))
