"""The CalMS21 1D-convolution behaviour classifier (the baseline of the CalMS21 and B-KinD papers).

For every frame ``t`` the network sees the features of frames ``t + o`` for the offsets
``o = -window, ..., -stride, 0, stride, ..., window`` (``window // stride`` steps each side;
the reference uses +-100 frames at stride 2, i.e. 101 time steps) and predicts the behaviour
of frame ``t``:

    BatchNorm1d(F)
    3 x [Conv1d(k=5, 128 / 64 / 32 channels, 'same' padding), BatchNorm1d, ReLU, MaxPool1d(2),
         Dropout(0.5)]
    Flatten, Linear -> C logits (softmax for multi-class, sigmoid for multi-label)

trained with Adam (lr 1e-3), batch 128, 15 epochs, cross-entropy (binary cross-entropy per
behaviour when multi-label). :func:`train_conv1d` can also train a number of optimiser steps
instead (the ``classify`` stage's budget, ``stages.classify.steps``) or stop at a wall-time
limit, under a progress bar over the steps.

Data handling:

* features are standardised per column with the mean and standard deviation of the *train*
  frames only (a constant column gets std 1);
* a non-finite feature (e.g. an agent missing from the frame) becomes 0 after
  standardisation, i.e. the train mean: the network cannot take NaN, and the mean is the
  value that carries no information about the frame;
* a window reaching past either end of its video is filled with zeros (the mean after
  standardisation), so windows never mix frames of two videos. The videos are stored once,
  concatenated with ``window`` zero rows around each, and a batch of windows is gathered
  from that array by index: memory grows with the number of frames, not ``frames x window``.
  Prediction holds even less: one batch of frames and the rows its windows reach
  (:meth:`Conv1DClassifier.predict_stream`, :mod:`classifiers.streaming`), so a video can be
  predicted from its rows read in chunks.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from classifiers.balance import class_weights
from classifiers.params import Conv1DParams
from classifiers.streaming import blocks
from pipeline.progress import progress

logger = logging.getLogger(__name__)


class Conv1DNet(nn.Module):
    """The network of the module docstring; input ``(batch, features, steps)``."""

    def __init__(self, n_features: int, n_classes: int, params: Conv1DParams):
        super().__init__()
        layers: list[nn.Module] = [nn.BatchNorm1d(n_features)]
        steps, ch_in = params.n_steps, n_features
        for ch in params.channels:
            layers += [
                nn.Conv1d(ch_in, ch, params.kernel_size, padding=params.kernel_size // 2),
                nn.BatchNorm1d(ch),
                nn.ReLU(inplace=True),
                nn.MaxPool1d(2),
                nn.Dropout(params.dropout),
            ]
            steps, ch_in = steps // 2, ch
        layers += [nn.Flatten(), nn.Linear(ch_in * steps, n_classes)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(batch, classes)``."""
        return self.net(x)


@dataclass
class FeatureNormaliser:
    """Per-column standardisation fitted on train frames; non-finite values become 0."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, videos: Sequence[np.ndarray]) -> FeatureNormaliser:
        """Mean and std of every column over all rows of ``videos`` (ignoring non-finite)."""
        data = np.concatenate([np.asarray(v, dtype=np.float64) for v in videos])
        data[~np.isfinite(data)] = np.nan
        count = np.sum(~np.isnan(data), axis=0)
        filled = np.nan_to_num(data)
        mean = filled.sum(axis=0) / np.maximum(count, 1)
        var = (np.where(np.isnan(data), 0.0, (data - mean) ** 2)).sum(axis=0) / np.maximum(count, 1)
        std = np.sqrt(var)
        std[(std < 1e-12) | (count == 0)] = 1.0
        empty = int((count == 0).sum())
        if empty:
            logger.warning("%d feature columns have no finite train value; they are all 0", empty)
        return cls(mean.astype(np.float32), std.astype(np.float32))

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Standardised float32 copy of ``x`` with non-finite entries set to 0."""
        out = (np.asarray(x, dtype=np.float32) - self.mean) / self.std
        out[~np.isfinite(out)] = 0.0
        return out


class WindowedVideos:
    """Normalised features of several videos in one zero-padded array, gathered by window.

    Parameters
    ----------
    videos
        ``(n_i, F)`` arrays, already normalised.
    pad
        Zero rows before each video and after the last one (>= the window half-width).
    device
        Where the array lives (windows are gathered there).
    """

    def __init__(self, videos: Sequence[np.ndarray], pad: int, device: str = "cpu"):
        if not videos:
            raise ValueError("no videos to classify")
        n_features = videos[0].shape[1]
        lengths = [len(v) for v in videos]
        self.starts = np.cumsum([0, *[n + pad for n in lengths[:-1]]]) + pad
        total = int(self.starts[-1] + lengths[-1] + pad)
        data = np.zeros((total, n_features), dtype=np.float32)
        for start, v in zip(self.starts, videos, strict=True):
            data[start : start + len(v)] = v
        self.data = torch.from_numpy(data).to(device)
        self.lengths = lengths

    def positions(self, video: int, frames: np.ndarray | None = None) -> np.ndarray:
        """Row positions of ``frames`` (row indices within the video; default all)."""
        idx = np.arange(self.lengths[video]) if frames is None else np.asarray(frames)
        return self.starts[video] + idx

    def gather(self, positions: np.ndarray, offsets: torch.Tensor) -> torch.Tensor:
        """Windows around ``positions`` as ``(batch, features, steps)``."""
        pos = torch.as_tensor(positions, device=self.data.device)
        return self.data[pos[:, None] + offsets[None, :]].transpose(1, 2)


@dataclass
class Conv1DClassifier:
    """A trained classifier: network, normaliser and parameters.

    Use :func:`train_conv1d` to make one and :meth:`predict_proba` to apply it. ``history``
    and ``info`` describe its training (see :func:`train_conv1d`); they are not in
    :meth:`state`.
    """

    net: Conv1DNet
    normaliser: FeatureNormaliser
    params: Conv1DParams
    n_classes: int
    history: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def context_frames(self) -> int:
        """Frames each side of a frame that its window reads (its last offset)."""
        return int(self.params.offsets[-1])

    def predict_stream(
        self, chunks: Iterable[np.ndarray], device: str = "cpu", batch_size: int = 1024
    ) -> Iterator[np.ndarray]:
        """Per-frame probabilities of one video whose raw feature rows come in ``chunks``.

        ``chunks``: the video's ``(n_i, F)`` rows in order, in pieces of any length. Yields
        ``(k, C)`` float32 arrays, one per batch of ``batch_size`` frames from the video's
        first frame on, in frame order: a batch is predicted once the chunks reach its
        window's last frame, so memory holds a batch and its context, not the video. Each
        batch is the same network input as in :meth:`predict_proba` of the whole video, so
        the values are identical to the bit whatever the chunks; windows are filled with
        zeros past the video's ends only.
        """
        self.net.to(device).eval()
        offsets = torch.as_tensor(self.params.offsets, device=device)
        reach = self.context_frames
        for block in blocks(chunks, batch_size, reach):
            data = WindowedVideos([self.normaliser.transform(block.rows)], reach, device)
            frames = data.positions(0, np.arange(block.start, block.stop))
            with torch.no_grad():
                logits = self.net(data.gather(frames, offsets))
                act = torch.sigmoid(logits) if self.params.multilabel else logits.softmax(dim=1)
            yield act.float().cpu().numpy()

    def predict_proba(
        self, videos: Sequence[np.ndarray], device: str = "cpu", batch_size: int = 1024
    ) -> list[np.ndarray]:
        """Per-frame probabilities ``(n_i, C)`` float32 for each video's raw features.

        Each video is predicted on its own (:meth:`predict_stream` with the whole video as one
        chunk), so these are the values the ``predict`` stage writes.
        """
        out = []
        for v in videos:
            probs = list(self.predict_stream([v], device, batch_size))
            out.append(
                np.concatenate(probs) if probs else np.zeros((0, self.n_classes), np.float32)
            )
        return out

    def state(self) -> dict:
        """Weights, normaliser and parameters as a ``torch.save``-able dict."""
        return {
            "state_dict": self.net.state_dict(),
            # tensors, not numpy arrays: the file then loads with weights_only=True
            "mean": torch.from_numpy(np.asarray(self.normaliser.mean)),
            "std": torch.from_numpy(np.asarray(self.normaliser.std)),
            "params": asdict(self.params),
            "n_classes": self.n_classes,
        }

    @classmethod
    def from_state(cls, state: dict) -> Conv1DClassifier:
        """Rebuild a classifier from :meth:`state`."""
        params = Conv1DParams(**{**state["params"], "channels": tuple(state["params"]["channels"])})
        net = Conv1DNet(len(state["mean"]), state["n_classes"], params)
        net.load_state_dict(state["state_dict"])
        normaliser = FeatureNormaliser(
            np.asarray(state["mean"], np.float32), np.asarray(state["std"], np.float32)
        )
        return cls(net, normaliser, params, state["n_classes"])


def loss_function(targets: torch.Tensor, n_classes: int, params: Conv1DParams) -> nn.Module:
    """The training loss, weighted by behaviour when ``params.class_weight`` is balanced."""
    if params.multilabel:
        if params.class_weight == "none":
            return nn.BCEWithLogitsLoss()
        pos = targets.sum(dim=0)
        return nn.BCEWithLogitsLoss(pos_weight=(len(targets) - pos) / pos.clamp(min=1))
    if params.class_weight == "none":
        return nn.CrossEntropyLoss()
    weight = class_weights(targets.cpu().numpy(), n_classes)
    return nn.CrossEntropyLoss(
        weight=torch.as_tensor(weight, dtype=torch.float32, device=targets.device)
    )


def train_conv1d(
    features: Sequence[np.ndarray],
    targets: Sequence[np.ndarray],
    n_classes: int,
    params: Conv1DParams | None = None,
    *,
    seed: int = 42,
    device: str = "cpu",
    validation: Sequence[np.ndarray] | None = None,
    patience: int = 3,
    steps: int | None = None,
    minutes: float | None = None,
) -> Conv1DClassifier:
    """Train the classifier on the frames of the given (train) videos.

    Parameters
    ----------
    features
        One ``(n_i, F)`` array of raw features per video (NaN allowed).
    targets
        Per video: ``(n_i,)`` class indices (-1: frame not used for training), or
        ``(n_i, C)`` 0/1 matrices when ``params.multilabel``.
    n_classes
        Number of behaviours ``C``.
    params
        Hyper-parameters (default: the CalMS21 baseline).
    seed
        Seeds weight initialisation, dropout and batch order.
    device
        ``"cpu"`` or ``"cuda"``.
    validation
        Per video, ``(n_i,)`` class indices of held-out validation frames of the same videos
        (-1 elsewhere; :func:`classifiers.validation.split_validation`). Training then stops
        once the validation loss has not improved for ``patience`` epochs, and the weights of
        the epoch with the lowest validation loss are kept. Single-label only.
    patience
        Epochs without a lower validation loss before training stops.
    steps
        Optimiser steps to train, in ``ceil(steps / steps_per_epoch)`` epochs of
        :meth:`~classifiers.params.Conv1DParams.steps_per_epoch` steps (the last one possibly
        short: it trains on the first batches of its shuffled order, and still gets its
        history row and validation loss). ``None``: ``params.epochs`` whole epochs.
    minutes
        A wall-time limit, checked after every step: the first step past it ends the epoch
        and training. It makes the result depend on the machine. ``None``: no limit.

    Returns
    -------
    Conv1DClassifier
        With ``history``: one dict per epoch (seed, epoch, steps (optimiser steps run by the
        end of the epoch), loss, val_loss (NaN without validation), best (the kept epoch),
        seconds); and ``info``: ``total_steps`` (the budget), ``steps`` (run), ``epoch`` (the
        last one run), ``kept_epoch``, ``stopped_by`` (``schedule``: the ``params.epochs``
        epochs ran; ``steps``: a ``steps`` budget other than that schedule ran; ``early_stop``;
        ``minutes``) and ``wall_seconds``.
    """
    params = params or Conv1DParams()
    if len(features) != len(targets) or not features:
        raise ValueError("features and targets must be non-empty lists of the same length")
    n_features = features[0].shape[1]
    for i, (f, t) in enumerate(zip(features, targets, strict=True)):
        if f.ndim != 2 or f.shape[1] != n_features:
            raise ValueError(f"video {i}: features must be (n, {n_features}), got {f.shape}")
        if len(t) != len(f):
            raise ValueError(f"video {i}: {len(f)} feature rows but {len(t)} targets")
        if params.multilabel and (t.ndim != 2 or t.shape[1] != n_classes):
            raise ValueError(f"video {i}: multi-label targets must be (n, {n_classes})")
        if not params.multilabel and (t.ndim != 1 or t.max(initial=-1) >= n_classes):
            raise ValueError(f"video {i}: targets must be class indices below {n_classes}")

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    normaliser = FeatureNormaliser.fit(features)
    data = WindowedVideos([normaliser.transform(f) for f in features], params.window, device)
    if params.multilabel:
        keep = [np.arange(len(t)) for t in targets]
        target_all = torch.as_tensor(np.concatenate(targets), dtype=torch.float32)
    else:
        keep = [np.flatnonzero(t >= 0) for t in targets]
        target_all = torch.as_tensor(
            np.concatenate([t[k] for t, k in zip(targets, keep, strict=True)])
        )
    positions = np.concatenate([data.positions(i, k) for i, k in enumerate(keep)])
    if len(positions) == 0:
        raise ValueError("no labelled train frame")
    if len(positions) == 1:
        raise ValueError("one labelled train frame: BatchNorm cannot train on a single sample")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    target_all = target_all.to(device)
    offsets = torch.as_tensor(params.offsets, device=device)
    if validation is not None:
        if params.multilabel:
            raise ValueError("a validation share is for single-label targets only")
        val_keep = [np.flatnonzero(np.asarray(v) >= 0) for v in validation]
        val_positions = np.concatenate([data.positions(i, k) for i, k in enumerate(val_keep)])
        val_targets = torch.as_tensor(
            np.concatenate([np.asarray(v)[k] for v, k in zip(validation, val_keep, strict=True)]),
            device=device,
        )
        if len(val_positions) == 0:
            raise ValueError("the validation share holds no labelled frame")

    spe = params.steps_per_epoch(len(positions))
    schedule = params.epochs * spe
    total = schedule if steps is None else steps
    limit = None if minutes is None else 60.0 * minutes
    net = Conv1DNet(n_features, n_classes, params).to(device)
    optimiser = torch.optim.Adam(net.parameters(), lr=params.lr)
    loss_fn = loss_function(target_all, n_classes, params)
    history = []
    best_loss, best_state, best_epoch = np.inf, None, -1
    step, stopped_by = 0, "schedule" if total == schedule else "steps"
    loss_sum, count = 0.0, 0
    origin = t0 = time.perf_counter()
    net.train()
    batches = _batches(rng, len(positions), params.batch_size, spe, total)
    with contextlib.closing(
        progress(batches, desc=f"classify seed {seed}", total=total, unit="step")
    ) as bar:
        for epoch, batch in bar:
            logits = net(data.gather(positions[batch], offsets))
            loss = loss_fn(logits, target_all[torch.as_tensor(batch, device=device)])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            loss_sum += float(loss.detach()) * len(batch)
            count += len(batch)
            step += 1
            if limit is not None and step < total and time.perf_counter() - origin >= limit:
                stopped_by = "minutes"
            if step % spe and step < total and stopped_by != "minutes":
                continue
            # The end of an epoch (or of a short last one): its history row and validation.
            val_loss = np.nan
            if validation is not None:
                val_loss = _mean_loss(
                    net, data, val_positions, val_targets, offsets, loss_fn, params
                )
                if val_loss < best_loss:
                    best_loss, best_epoch = val_loss, epoch
                    best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
                net.train()
            history.append(
                {
                    "seed": seed,
                    "epoch": epoch,
                    "steps": step,
                    "loss": loss_sum / count,
                    "val_loss": val_loss,
                    "seconds": time.perf_counter() - t0,
                }
            )
            logger.debug("seed %d epoch %d loss %.4f", seed, epoch, history[-1]["loss"])
            loss_sum, count, t0 = 0.0, 0, time.perf_counter()
            if stopped_by == "minutes":
                logger.info(
                    "seed %d: out of time: the %.3g-minute limit stopped training at step %d "
                    "of %d, in epoch %d",
                    seed,
                    minutes,
                    step,
                    total,
                    epoch,
                )
                break
            if validation is not None and epoch - best_epoch >= patience and step < total:
                stopped_by = "early_stop"
                logger.info(
                    "seed %d: validation loss not lower for %d epochs; stopping at epoch %d and "
                    "keeping epoch %d",
                    seed,
                    patience,
                    epoch,
                    best_epoch,
                )
                break
    if best_state is not None:
        net.load_state_dict(best_state)
    kept = best_epoch if validation is not None else history[-1]["epoch"]
    for row in history:
        row["best"] = row["epoch"] == kept
    info = {
        "total_steps": total,
        "steps": step,
        "epoch": history[-1]["epoch"],
        "kept_epoch": kept,
        "stopped_by": stopped_by,
        "wall_seconds": round(time.perf_counter() - origin, 2),
    }
    return Conv1DClassifier(net.cpu(), normaliser, params, n_classes, history, info)


def _batches(
    rng: np.random.Generator, n_frames: int, batch_size: int, spe: int, total: int
) -> Iterator[tuple[int, np.ndarray]]:
    """(epoch, frame indices) of ``total`` steps, ``spe`` per epoch, each epoch reshuffled.

    An epoch's order is drawn when the epoch starts, as a loop over whole epochs draws it, so
    a budget of whole epochs trains exactly what that loop did.
    """
    for epoch in range(math.ceil(total / spe)):
        order = rng.permutation(n_frames)
        for b in range(min(spe, total - epoch * spe)):
            yield epoch, order[b * batch_size : (b + 1) * batch_size]


@torch.no_grad()
def _mean_loss(net, data, positions, targets, offsets, loss_fn, params, batch_size=1024) -> float:
    """The loss over the given window positions, in evaluation mode (no dropout)."""
    net.eval()
    total = 0.0
    for s in range(0, len(positions), batch_size):
        logits = net(data.gather(positions[s : s + batch_size], offsets))
        total += float(loss_fn(logits, targets[s : s + batch_size])) * len(logits)
    return total / len(positions)
