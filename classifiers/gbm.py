"""Gradient-boosted trees on windowed features: the small-data behaviour classifier.

The kind of model SimBA and JAABA users already trust: every frame is described by its own
features and, for each half-width ``w`` of ``windows``, the mean, the standard deviation and
the change (mean of ``t .. t+w`` minus mean of ``t-w .. t``) of every feature over the frames
``t-w .. t+w``. Windows are cut at the ends of each video (never mixing two videos) and skip
non-finite values (an agent missing from a frame); a window with no finite value is NaN,
which the trees route as missing. scikit-learn's ``HistGradientBoostingClassifier`` learns
one tree per behaviour and boosting iteration, with balanced class weights by default (a rare
behaviour counts as much as a common one) and a fixed number of iterations (its own early
stopping would validate on frames that neighbour the training frames).

Each windowed feature is quantised to at most 255 quantile bins of the train frames by this
module (:func:`fit_edges`, :func:`quantise`) before scikit-learn sees it: scikit-learn then
keeps those bins as they are, where with sample weights (the class balance) its own binning
computes a weighted percentile per bin and feature in Python, minutes for a few thousand
features. The same edges quantise the features at prediction.

The fitted trees are exported to plain arrays (:meth:`GBMClassifier.state`), so a saved
classifier loads with ``torch.load(..., weights_only=True)``, needs no pickle, and predicts
with the same code that wrote the run's predictions. Prediction computes the windowed
features in blocks of frames (:mod:`classifiers.streaming`), so memory does not grow with the
length of a video, and a video can be predicted from its rows read in chunks.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from classifiers.balance import class_weights
from classifiers.params import GBMParams
from classifiers.streaming import blocks
from pipeline.errors import BkindError

logger = logging.getLogger(__name__)

#: Fields of a tree node that prediction needs (from scikit-learn's predictor records).
NODE_FIELDS = ("value", "feature_idx", "num_threshold", "missing_go_to_left", "left", "right")
CHUNK = 4096  # frames of windowed features held at once when predicting
MAX_BINS = 255  # scikit-learn's largest number of bins for non-missing values


def _window_sums(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative sums (with a leading zero row) of finite values, their squares and counts."""
    finite = np.isfinite(x)
    v = np.where(finite, x, 0.0).astype(np.float64)
    zero = np.zeros((1, x.shape[1]))
    s = np.concatenate([zero, np.cumsum(v, axis=0)])
    s2 = np.concatenate([zero, np.cumsum(v * v, axis=0)])
    c = np.concatenate([zero, np.cumsum(finite, axis=0, dtype=np.float64)])
    return s, s2, c


def window_features(x: np.ndarray, windows: Sequence[int], rows: slice | None = None) -> np.ndarray:
    """Windowed features ``(n, F * (1 + 3 * len(windows)))`` float32 of one video's ``(n, F)``.

    Column blocks: the features themselves, then for each half-width the mean, std and change
    (module docstring). ``rows`` selects the frames to describe (windows still read the
    frames around them).
    """
    n = len(x)
    rows = rows or slice(0, n)
    t = np.arange(n)[rows]
    s, s2, c = _window_sums(x)

    def mean_between(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cnt = c[hi] - c[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            return (s[hi] - s[lo]) / cnt, cnt

    blocks = [x[rows].astype(np.float32)]
    for w in windows:
        lo, hi, mid = np.maximum(t - w, 0), np.minimum(t + w + 1, n), t + 1
        mean, cnt = mean_between(lo, hi)
        with np.errstate(invalid="ignore", divide="ignore"):
            var = (s2[hi] - s2[lo]) / cnt - mean**2
        std = np.sqrt(np.maximum(var, 0.0))
        change = mean_between(mid - 1, hi)[0] - mean_between(lo, mid)[0]
        blocks += [mean.astype(np.float32), std.astype(np.float32), change.astype(np.float32)]
    return np.concatenate(blocks, axis=1)


def fit_edges(x: np.ndarray, max_bins: int = MAX_BINS) -> np.ndarray:
    """Quantile bin edges ``(F, max_bins - 1)`` of each column of ``x`` (NaN ignored).

    Repeated edges (a column with few distinct values) are kept; :func:`quantise` then
    simply never uses the empty bins. A column without finite values gets +inf edges.
    """
    q = np.linspace(0, 100, max_bins + 1)[1:-1]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        edges = np.nanpercentile(x.astype(np.float64), q, axis=0).T
    return np.where(np.isnan(edges), np.inf, edges)


def quantise(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin indices (float32; NaN stays NaN) of ``x`` under per-column ``edges``."""
    out = np.empty(x.shape, np.float32)
    for j in range(x.shape[1]):
        col = x[:, j]
        out[:, j] = np.searchsorted(edges[j], col, side="right")
        out[np.isnan(col), j] = np.nan
    return out


def _tree_arrays(nodes: np.ndarray) -> dict[str, torch.Tensor]:
    return {f: torch.from_numpy(np.ascontiguousarray(nodes[f])) for f in NODE_FIELDS}


def _tree_predict(tree: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Leaf values of one exported tree for the rows of ``x`` (scikit-learn's routing)."""
    idx = np.zeros(len(x), np.int64)
    rows = np.arange(len(x))
    left, right = tree["left"].astype(np.int64), tree["right"].astype(np.int64)
    leaf = left == 0  # scikit-learn's leaves have no children (index 0 is the root)
    active = ~leaf[idx]
    while active.any():
        i = idx[active]
        v = x[rows[active], tree["feature_idx"][i]]
        go_left = np.where(
            np.isnan(v), tree["missing_go_to_left"][i] == 1, v <= tree["num_threshold"][i]
        )
        idx[active] = np.where(go_left, left[i], right[i])
        active = ~leaf[idx]
    return tree["value"][idx]


@dataclass
class GBMClassifier:
    """A trained classifier: exported trees and parameters (see :func:`train_gbm`)."""

    params: GBMParams
    n_classes: int
    n_inputs: int
    classes: list[int]  # behaviour index of each score column (behaviours seen in training)
    baseline: np.ndarray  # (len(classes),) or (1,) raw score before the first tree
    trees: list[list[dict[str, np.ndarray]]]  # [iteration][score column]
    edges: np.ndarray  # (windowed features, MAX_BINS - 1) quantisation edges
    history: list[dict] = field(default_factory=list)

    def _proba(self, feats: np.ndarray) -> np.ndarray:
        k = len(self.baseline)
        raw = np.tile(self.baseline.astype(np.float64), (len(feats), 1))
        for iteration in self.trees:
            for j in range(k):
                raw[:, j] += _tree_predict(iteration[j], feats)
        if k == 1:  # two behaviours seen in training: one logistic score
            p1 = 1.0 / (1.0 + np.exp(-raw[:, 0]))
            seen = np.stack([1.0 - p1, p1], axis=1)
        else:
            raw -= raw.max(axis=1, keepdims=True)
            e = np.exp(raw)
            seen = e / e.sum(axis=1, keepdims=True)
        out = np.zeros((len(feats), self.n_classes), np.float32)
        out[:, self.classes] = seen
        return out

    @property
    def context_frames(self) -> int:
        """Frames each side of a frame that its windowed features read (the widest window)."""
        return self.params.margin

    def predict_stream(
        self, chunks: Iterable[np.ndarray], device: str = "cpu"
    ) -> Iterator[np.ndarray]:
        """Per-frame probabilities of one video whose raw feature rows come in ``chunks``.

        ``chunks``: the video's ``(n_i, F)`` rows in order, in pieces of any length. Yields
        ``(k, C)`` float32 arrays, one per block of ``CHUNK`` frames from the video's first
        frame on, in frame order, each computed from the block and :attr:`context_frames`
        rows each side (windows are cut at the video's ends only): the same arithmetic as
        :meth:`predict_proba` of the whole video, so the values are identical to the bit.
        ``device`` is accepted for the same call as the 1D-conv classifier.
        """
        for block in blocks(self._checked(chunks), CHUNK, self.context_frames):
            feats = window_features(block.rows, self.params.windows, slice(block.start, block.stop))
            yield self._proba(quantise(feats, self.edges))

    def _checked(self, chunks: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        for x in chunks:
            if x.ndim != 2 or x.shape[1] != self.n_inputs:
                raise ValueError(f"features must be (n, {self.n_inputs}), got {x.shape}")
            yield x

    def predict_proba(self, videos: Sequence[np.ndarray], device: str = "cpu") -> list[np.ndarray]:
        """Per-frame probabilities ``(n_i, C)`` float32 for each video's raw features.

        Each video is predicted on its own, in blocks of ``CHUNK`` frames
        (:meth:`predict_stream` with the whole video as one chunk), so memory does not grow
        with the length of a video beyond the video itself. ``device`` is accepted for the
        same call as the 1D-conv classifier; trees run on the CPU.
        """
        out = []
        for x in videos:
            parts = list(self.predict_stream([x]))
            out.append(
                np.concatenate(parts) if parts else np.zeros((0, self.n_classes), np.float32)
            )
        return out

    def state(self) -> dict:
        """Trees and parameters as plain containers and tensors (``weights_only`` loadable)."""
        return {
            "kind": "gbm",
            "params": {
                k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.params).items()
            },
            "n_classes": self.n_classes,
            "n_inputs": self.n_inputs,
            "classes": list(self.classes),
            "baseline": torch.from_numpy(np.asarray(self.baseline, np.float64)),
            "edges": torch.from_numpy(np.asarray(self.edges, np.float64)),
            "trees": [
                [{f: torch.as_tensor(t[f]) for f in NODE_FIELDS} for t in it] for it in self.trees
            ],
        }

    @classmethod
    def from_state(cls, state: dict) -> GBMClassifier:
        """Rebuild a classifier from :meth:`state`."""
        params = GBMParams(**{**state["params"], "windows": tuple(state["params"]["windows"])})
        trees = [[{f: t[f].numpy() for f in NODE_FIELDS} for t in it] for it in state["trees"]]
        return cls(
            params,
            int(state["n_classes"]),
            int(state["n_inputs"]),
            [int(c) for c in state["classes"]],
            state["baseline"].numpy(),
            trees,
            state["edges"].numpy(),
        )


def _log_loss(clf: GBMClassifier, x: np.ndarray, y: np.ndarray) -> float:
    p = clf._proba(x)
    return float(-np.mean(np.log(np.clip(p[np.arange(len(y)), y], 1e-12, None))))


def train_gbm(
    features: Sequence[np.ndarray],
    targets: Sequence[np.ndarray],
    n_classes: int,
    params: GBMParams | None = None,
    *,
    seed: int = 42,
    validation: Sequence[np.ndarray] | None = None,
    patience: int = 10,
) -> GBMClassifier:
    """Train the classifier on the frames of the given (train) videos.

    Parameters
    ----------
    features
        One ``(n_i, F)`` array of raw features per video (NaN allowed).
    targets
        Per video: ``(n_i,)`` class indices (-1: frame not used for training).
    n_classes
        Number of behaviours ``C``.
    params
        Hyper-parameters.
    seed
        Which of every ``train_stride`` labelled frames are trained on (``seed mod stride``),
        and scikit-learn's random state.

    validation
        Per video, ``(n_i,)`` class indices of held-out validation frames of the same videos
        (-1 elsewhere; :func:`classifiers.validation.split_validation`): boosting then stops
        once the validation loss has not improved for ``patience`` iterations.
    patience
        Iterations without a lower validation loss before boosting stops.

    Returns
    -------
    GBMClassifier
        With ``history``: one dict (seed, epoch and steps: the number of iterations kept,
        loss: mean train log-loss, val_loss (NaN without validation), best, seconds).
    """
    from sklearn.ensemble import HistGradientBoostingClassifier

    params = params or GBMParams()
    if len(features) != len(targets) or not features:
        raise ValueError("features and targets must be non-empty lists of the same length")
    n_inputs = features[0].shape[1]
    xs, ys, xv, yv = [], [], [], []
    for i, (f, t) in enumerate(zip(features, targets, strict=True)):
        if f.ndim != 2 or f.shape[1] != n_inputs:
            raise ValueError(f"video {i}: features must be (n, {n_inputs}), got {f.shape}")
        if t.ndim != 1 or len(t) != len(f) or t.max(initial=-1) >= n_classes:
            raise ValueError(f"video {i}: targets must be ({len(f)},) class indices < {n_classes}")
        keep = np.flatnonzero(t >= 0)[seed % params.train_stride :: params.train_stride]
        described = window_features(f, params.windows)
        xs.append(described[keep])
        ys.append(t[keep])
        if validation is not None:
            v = np.asarray(validation[i])
            held = np.flatnonzero(v >= 0)
            xv.append(described[held])
            yv.append(v[held])
    x, y = np.concatenate(xs), np.concatenate(ys).astype(np.int64)
    edges = fit_edges(x)
    x = quantise(x, edges)
    if len(np.unique(y)) < 2:
        raise BkindError(
            f"gbm needs at least two behaviours among the train frames, got {np.unique(y).tolist()}"
        )
    balanced = params.class_weight == "balanced"
    weights = class_weights(y, n_classes)[y] if balanced else None
    val: dict = {}
    if validation is not None:
        x_val, y_val = quantise(np.concatenate(xv), edges), np.concatenate(yv).astype(np.int64)
        unseen = sorted(set(np.unique(y_val).tolist()) - set(np.unique(y).tolist()))
        keep_val = ~np.isin(y_val, unseen)  # the trees cannot score a class they never saw
        x_val, y_val = x_val[keep_val], y_val[keep_val]
        if len(y_val) == 0:
            raise BkindError("the validation share holds no frame of a trained behaviour")
        val = {"X_val": x_val, "y_val": y_val}
        if balanced:
            val["sample_weight_val"] = class_weights(y, n_classes)[y_val]
    t0 = time.perf_counter()
    model = HistGradientBoostingClassifier(
        max_iter=params.max_iter,
        learning_rate=params.learning_rate,
        max_leaf_nodes=params.max_leaf_nodes,
        l2_regularization=params.l2_regularization,
        early_stopping=validation is not None,
        n_iter_no_change=patience,
        scoring="loss",
        random_state=seed,
    )
    model.fit(x, y, sample_weight=weights, **val)
    trees = [[_tree_arrays(p.nodes) for p in it] for it in model._predictors]
    clf = GBMClassifier(
        params,
        n_classes,
        n_inputs,
        [int(c) for c in model.classes_],
        np.asarray(model._baseline_prediction, np.float64).ravel(),
        [[{f: v.numpy() for f, v in t.items()} for t in it] for it in trees],
        edges,
    )
    loss = _log_loss(clf, x, y)
    clf.history.append(
        {
            "seed": seed,
            "epoch": len(trees),
            "steps": len(trees),
            "loss": loss,
            "val_loss": _log_loss(clf, val["X_val"], val["y_val"]) if val else np.nan,
            "best": True,
            "seconds": time.perf_counter() - t0,
        }
    )
    logger.info(
        "gbm seed %d: %d frames x %d inputs, %d trees in %.1f s, train log-loss %.4f",
        seed,
        *x.shape,
        sum(len(it) for it in trees),
        clf.history[-1]["seconds"],
        loss,
    )
    return clf
