"""A validation share of the train frames that shares no bout, and no window, with training.

Neighbouring frames are near copies of each other, so a validation set of random frames
would score the classifier on frames it has as good as seen. Here each train video is cut
into contiguous blocks at bout boundaries (a cut never falls inside a run of one label), whole
blocks are drawn for validation until they hold the asked share of the labelled frames, and
the ``guard`` frames of the training side next to every validation block are used for neither
(a classifier that sees ``t - guard .. t + guard`` never sees a validation frame's features
while it trains). Per-behaviour decision thresholds are then chosen on the validation frames
(:func:`choose_thresholds`) and applied with :func:`decide`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.errors import BkindError

UNUSED = -1  # target of a frame that is not trained on (or not validated on)


def _cuts(y: np.ndarray, blocks: int) -> np.ndarray:
    """Block borders of one video: equally spaced positions moved to the nearest run start."""
    starts = np.flatnonzero(np.concatenate([[True], y[1:] != y[:-1]]))
    wanted = np.linspace(0, len(y), blocks + 1)[1:-1]
    nearest = (
        starts[np.abs(starts[None, :] - wanted[:, None]).argmin(axis=1)] if len(wanted) else []
    )
    return np.unique(np.concatenate([[0], nearest, [len(y)]]).astype(np.int64))


def split_validation(
    targets: Sequence[np.ndarray],
    share: float,
    guard: int,
    seed: int,
    blocks_per_video: int = 10,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Split the labelled frames of train videos into a training and a validation part.

    Parameters
    ----------
    targets
        Per video, ``(n_i,)`` class indices (``-1``: not labelled / not used).
    share
        Wanted share of the labelled frames in validation (whole blocks: approximately).
    guard
        Frames next to a validation block that are left out of training.
    seed
        Seeds the choice of blocks.
    blocks_per_video
        Blocks each video is cut into.

    Returns
    -------
    (train, validation)
        Two lists of target arrays like ``targets``, with ``-1`` where a frame is not in that
        part. Both parts are non-empty, and every behaviour of the labelled frames keeps train
        frames: a block whose validation (with its guards) would take the last of them stays
        in training, so a behaviour with a single bout is never validated on.
    """
    if not 0 < share < 1:
        raise ValueError(f"validation share must be in (0, 1), got {share}")
    blocks = []  # (video, start, stop, labelled frames)
    for i, y in enumerate(targets):
        edges = _cuts(np.asarray(y), blocks_per_video)
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            blocks.append((i, int(a), int(b), int((np.asarray(y[a:b]) >= 0).sum())))
    total = sum(n for *_, n in blocks)
    labelled = [b for b in blocks if b[3] > 0]
    if len(labelled) < 2:
        raise BkindError(
            f"the train videos have {len(labelled)} labelled block(s): too few to hold out "
            "a validation share (use longer videos or validation: 0)"
        )
    order = np.random.default_rng(seed).permutation(len(labelled))
    train = [np.asarray(y).copy() for y in targets]
    val = [np.full(len(y), UNUSED, dtype=np.asarray(y).dtype) for y in targets]
    n_classes = 1 + max(int(np.max(y, initial=-1)) for y in train)
    left = sum(np.bincount(y[y >= 0], minlength=n_classes) for y in train)
    held = 0
    for j in order[:-1]:  # at least one block stays for training
        if held >= share * total:
            break
        i, a, b, n = labelled[j]
        lo, hi = max(0, a - guard), min(len(train[i]), b + guard)
        lost = np.bincount(train[i][lo:hi][train[i][lo:hi] >= 0], minlength=n_classes)
        if ((left > 0) & (left <= lost)).any():
            # It would take every train frame of a behaviour: the classifier could not learn
            # it at all (a rare behaviour with one or two bouts is the usual case).
            continue
        val[i][a:b] = targets[i][a:b]
        train[i][lo:hi] = UNUSED
        left -= lost
        held += n
    if held == 0:
        raise BkindError(
            f"no block of the train videos can be held out for validation without taking, "
            f"with its {guard}-frame guards, every train frame of some behaviour (use longer "
            "videos, a smaller window or validation: 0)"
        )
    return train, val


def choose_thresholds(
    y: np.ndarray, probs: np.ndarray, other: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Per behaviour, the probability threshold with the best F1 on ``(y, probs)``.

    Returns ``(thresholds, f1)`` of shape ``(C,)``; the background behaviour ``other`` and a
    behaviour with no validation frame keep 0.5 (and F1 NaN). So does a behaviour whose best
    cut is no better than calling every frame that behaviour: the classifier ranks its
    validation frames no better than chance, and a near-zero threshold would make
    :func:`decide` give it every frame where its probability is above 0 (the demo's ground
    truth with ``validation: 0.2`` chose 0.0 for attack, at validation F1 0.04).
    """
    n_classes = probs.shape[1]
    thresholds, best = np.full(n_classes, 0.5), np.full(n_classes, np.nan)
    for c in range(n_classes):
        truth = y == c
        if c == other or not truth.any():
            continue
        order = np.argsort(-probs[:, c], kind="stable")
        p, t = probs[order, c], truth[order]
        tp = np.cumsum(t)
        predicted = np.arange(1, len(p) + 1)
        f1 = 2 * tp / (predicted + truth.sum())
        # Only where the next probability is lower is "p >= this value" a real cut.
        last = np.concatenate([p[1:] < p[:-1], [True]])
        k = int(np.flatnonzero(last)[np.argmax(f1[last])])
        everything = 2 * truth.sum() / (len(p) + truth.sum())  # F1 of "every frame is c"
        if f1[k] > everything + 1e-12 and predicted[k] < len(p):
            thresholds[c], best[c] = p[k], f1[k]
    return thresholds, best


def decide(probs: np.ndarray, thresholds: np.ndarray | None, other: int | None) -> np.ndarray:
    """Hard per-frame classes: the behaviour furthest above its threshold, else ``other``.

    Without thresholds (or without a background behaviour) this is the argmax.
    """
    if thresholds is None or other is None:
        return probs.argmax(axis=1)
    ratio = probs / np.maximum(thresholds, 1e-12)
    ratio[:, other] = -np.inf
    best = ratio.argmax(axis=1)
    above = ratio[np.arange(len(probs)), best] >= 1.0
    return np.where(above, best, other)
