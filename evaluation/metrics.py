"""Behaviour-classification metrics: per-behaviour AP, MAP, F1 and their spread over seeds.

Definitions (the README quotes them):

* **AP** of behaviour ``b``: :func:`sklearn.metrics.average_precision_score` of the binary
  ground truth ``y == b`` against the predicted probability of ``b`` over all scored frames.
* **MAP**: the mean of the AP of every behaviour other than ``other`` (the CalMS21 protocol).
* **F1** of behaviour ``b``: the prediction of a frame is the argmax of its probabilities
  (multi-class) or every behaviour with probability >= 0.5 (multi-label), unless the caller
  gives its own hard predictions (e.g. per-behaviour thresholds chosen on a validation share,
  and a minimum bout length: :mod:`stages.evaluate`); ``F1 = 2 TP / (2 TP + FP + FN)``.  **Macro F1**: the mean F1 over behaviours other than
  ``other``.
* Over seeds: the mean and the sample standard deviation (``ddof=1``; NaN for one seed).

A behaviour that has no positive frame in the scored ground truth has no defined AP, and its
F1 only measures false positives, so both are reported as NaN with a warning (never a silent
0) and are left out of MAP and macro F1.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd
from sklearn.metrics import average_precision_score, confusion_matrix, precision_recall_curve

from pipeline.labels import OTHER

logger = logging.getLogger(__name__)


class UndefinedMetricWarning(UserWarning):
    """A metric is NaN because the behaviour does not occur in the scored ground truth."""


def _binary_truth(y_true: np.ndarray, n_classes: int) -> np.ndarray:
    """``(n, C)`` 0/1 matrix from class indices or an already multi-hot matrix."""
    y_true = np.asarray(y_true)
    if y_true.ndim == 2:
        if y_true.shape[1] != n_classes:
            raise ValueError(f"targets have {y_true.shape[1]} columns, expected {n_classes}")
        return (y_true > 0.5).astype(np.int8)
    if y_true.min(initial=0) < 0 or y_true.max(initial=0) >= n_classes:
        raise ValueError(f"class index out of range 0..{n_classes - 1}")
    out = np.zeros((len(y_true), n_classes), dtype=np.int8)
    out[np.arange(len(y_true)), y_true] = 1
    return out


def _check(y_true: np.ndarray, probs: np.ndarray, behaviours: Sequence[str]) -> np.ndarray:
    probs = np.asarray(probs, dtype=np.float64)
    if probs.ndim != 2 or probs.shape[1] != len(behaviours):
        raise ValueError(
            f"probabilities must be (n, {len(behaviours)}) for behaviours {list(behaviours)}, "
            f"got shape {probs.shape}"
        )
    if len(y_true) != len(probs):
        raise ValueError(f"{len(y_true)} targets but {len(probs)} rows of probabilities")
    if not np.isfinite(probs).all():
        raise ValueError("probabilities contain NaN or infinite values")
    return probs


def _warn_absent(behaviour: str, metric: str) -> None:
    warnings.warn(
        f"behaviour {behaviour!r} has no positive frame in the scored ground truth; "
        f"its {metric} is reported as NaN and left out of the averages",
        UndefinedMetricWarning,
        stacklevel=3,
    )


def average_precision(
    y_true: np.ndarray, probs: np.ndarray, behaviours: Sequence[str]
) -> dict[str, float]:
    """Per-behaviour average precision.

    Parameters
    ----------
    y_true
        ``(n,)`` class indices into ``behaviours`` or ``(n, C)`` multi-hot targets.
    probs
        ``(n, C)`` predicted probabilities (any monotone score works).
    behaviours
        Names of the ``C`` columns.

    Returns
    -------
    dict
        behaviour -> AP; NaN (with an :class:`UndefinedMetricWarning`) when the behaviour has
        no positive frame.
    """
    probs = _check(y_true, probs, behaviours)
    truth = _binary_truth(y_true, len(behaviours))
    out: dict[str, float] = {}
    for c, name in enumerate(behaviours):
        if truth[:, c].sum() == 0:
            _warn_absent(name, "AP")
            out[name] = math.nan
        else:
            out[name] = float(average_precision_score(truth[:, c], probs[:, c]))
    return out


def mean_average_precision(ap: Mapping[str, float], other: str = OTHER) -> float:
    """MAP: mean AP over behaviours other than ``other``, ignoring NaN (undefined) entries.

    Returns NaN when no behaviour other than ``other`` has a defined AP.
    """
    values = [v for k, v in ap.items() if k != other and not math.isnan(v)]
    return float(np.mean(values)) if values else math.nan


def predict_labels(probs: np.ndarray, *, multilabel: bool = False) -> np.ndarray:
    """Hard predictions: argmax indices ``(n,)``, or ``probs >= 0.5`` ``(n, C)`` if multi-label."""
    probs = np.asarray(probs)
    if multilabel:
        return (probs >= 0.5).astype(np.int8)
    return probs.argmax(axis=1)


def f1_scores(
    y_true: np.ndarray,
    probs: np.ndarray,
    behaviours: Sequence[str],
    *,
    multilabel: bool = False,
    pred: np.ndarray | None = None,
) -> dict[str, float]:
    """Per-behaviour F1 of the hard predictions (argmax, or >= 0.5 when ``multilabel``).

    ``pred``: the hard predictions (class indices) to score instead.

    Returns
    -------
    dict
        behaviour -> F1; NaN (with a warning) when the behaviour has no positive frame.
    """
    probs = _check(y_true, probs, behaviours)
    truth = _binary_truth(y_true, len(behaviours)).astype(bool)
    if pred is None:
        pred = predict_labels(probs, multilabel=multilabel)
    pred = _binary_truth(pred, len(behaviours)).astype(bool)
    out: dict[str, float] = {}
    for c, name in enumerate(behaviours):
        t, p = truth[:, c], pred[:, c]
        if not t.any():
            _warn_absent(name, "F1")
            out[name] = math.nan
            continue
        tp = int(np.sum(t & p))
        out[name] = 2.0 * tp / (2.0 * tp + int(np.sum(~t & p)) + int(np.sum(t & ~p)))
    return out


def macro_f1(f1: Mapping[str, float], other: str = OTHER) -> float:
    """Mean F1 over behaviours other than ``other``, ignoring NaN entries."""
    return mean_average_precision(f1, other=other)


def confusion(y_true: np.ndarray, probs: np.ndarray, behaviours: Sequence[str]) -> np.ndarray:
    """``(C, C)`` confusion matrix of argmax predictions; rows: ground truth, columns: predicted.

    Multi-hot targets use their argmax as the single true class.
    """
    probs = _check(y_true, probs, behaviours)
    y = np.asarray(y_true)
    if y.ndim == 2:
        y = y.argmax(axis=1)
    return confusion_matrix(y, probs.argmax(axis=1), labels=np.arange(len(behaviours)))


def pr_curve(
    y_true: np.ndarray, probs: np.ndarray, behaviours: Sequence[str], behaviour: str
) -> tuple[np.ndarray, np.ndarray] | None:
    """Precision and recall arrays of one behaviour, or None when it has no positive frame."""
    probs = _check(y_true, probs, behaviours)
    c = list(behaviours).index(behaviour)
    truth = _binary_truth(y_true, len(behaviours))[:, c]
    if truth.sum() == 0:
        return None
    precision, recall, _ = precision_recall_curve(truth, probs[:, c])
    return precision, recall


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``) of the finite values.

    Returns ``(nan, nan)`` for no finite value and ``(mean, nan)`` for one.
    """
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    if arr.size == 0:
        return math.nan, math.nan
    if arr.size == 1:
        return float(arr[0]), math.nan
    return float(arr.mean()), float(arr.std(ddof=1))


METRIC_COLUMNS = ("split", "metric", "behaviour", "seed", "value")


def score_seeds(
    y_true: np.ndarray,
    probs_by_seed: Mapping[int, np.ndarray],
    behaviours: Sequence[str],
    *,
    split: str = "test",
    multilabel: bool = False,
    other: str = OTHER,
    prefix: str = "",
    decisions: Mapping[int, np.ndarray] | None = None,
) -> pd.DataFrame:
    """All classification metrics of several seeds as rows of the ``metrics.parquet`` contract.

    Per seed: ``AP`` and ``F1`` per behaviour, ``MAP`` and ``F1_macro`` (behaviour null).
    Over seeds (seed null): ``<metric>_mean`` and ``<metric>_std`` for each of them.

    Parameters
    ----------
    y_true
        Targets of the scored frames (class indices or multi-hot).
    probs_by_seed
        seed -> ``(n, C)`` probabilities of the same frames.
    behaviours
        Column names of the probabilities.
    split
        Value of the ``split`` column.
    multilabel
        Hard predictions for F1 by threshold 0.5 instead of argmax.
    other
        Background behaviour, excluded from MAP and macro F1.
    prefix
        Prepended to every metric name (e.g. ``"gt_keypoints/"`` for a comparison run).
    decisions
        seed -> ``(n,)`` hard predictions that the F1 scores instead of the argmax.

    Returns
    -------
    pandas.DataFrame
        Columns split, metric, behaviour, seed, value.
    """
    rows: list[tuple[str, str, str | None, int | None, float]] = []
    per_seed: dict[tuple[str, str | None], list[float]] = {}

    def add(metric: str, behaviour: str | None, seed: int, value: float) -> None:
        rows.append((split, prefix + metric, behaviour, seed, value))
        per_seed.setdefault((metric, behaviour), []).append(value)

    # Warn once per behaviour here, not once per seed and metric below.
    positives = _binary_truth(y_true, len(behaviours)).sum(axis=0)
    absent = [b for b, n in zip(behaviours, positives, strict=True) if n == 0]
    if absent:
        warnings.warn(
            f"{split}: behaviours with no positive frame in the scored ground truth: {absent}; "
            "their AP and F1 are reported as NaN and left out of MAP and macro F1",
            UndefinedMetricWarning,
            stacklevel=2,
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        for seed, probs in probs_by_seed.items():
            ap = average_precision(y_true, probs, behaviours)
            pred = None if decisions is None else decisions[seed]
            f1 = f1_scores(y_true, probs, behaviours, multilabel=multilabel, pred=pred)
            for b in behaviours:
                add("AP", b, int(seed), ap[b])
                add("F1", b, int(seed), f1[b])
            add("MAP", None, int(seed), mean_average_precision(ap, other))
            add("F1_macro", None, int(seed), macro_f1(f1, other))
    for (metric, behaviour), values in per_seed.items():
        mean, std = mean_std(values)
        rows.append((split, f"{prefix}{metric}_mean", behaviour, None, mean))
        rows.append((split, f"{prefix}{metric}_std", behaviour, None, std))
    return metrics_frame(rows)


def metrics_frame(rows: Iterable[tuple] | pd.DataFrame) -> pd.DataFrame:
    """Rows (split, metric, behaviour, seed, value) as a DataFrame with the contract's dtypes."""
    df = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(rows, columns=METRIC_COLUMNS)
    df = df.loc[:, list(METRIC_COLUMNS)].copy()
    df["split"] = df["split"].astype(str)
    df["metric"] = df["metric"].astype(str)
    df["behaviour"] = df["behaviour"].astype("string")
    df["seed"] = df["seed"].astype("Int32")
    df["value"] = df["value"].astype("float64")
    return df.reset_index(drop=True)


def headline(metrics: pd.DataFrame, metric: str) -> float | None:
    """A project-level figure (no behaviour, no seed) of a ``metrics.parquet`` table, or None."""
    sel = metrics[
        (metrics["metric"] == metric) & metrics["seed"].isna() & metrics["behaviour"].isna()
    ]
    return float(sel["value"].iloc[0]) if len(sel) else None
