"""The ``classify`` stage: behaviour classifiers, trained on the labelled train videos.

A global stage that only trains. It reads the ``features`` table and the behaviour labels of
every train video with labels (no other video: adding or relabelling a test video leaves it
fresh) and trains one classifier per seed. ``classifier: conv1d`` (the default) is the
CalMS21 1D-conv baseline (:class:`~classifiers.conv1d.Conv1DClassifier`), as in the papers'
protocol; ``classifier: gbm`` is gradient-boosted trees on windowed features
(:class:`~classifiers.gbm.GBMClassifier`), which often wins on small projects. The
per-video ``predict`` stage (:mod:`stages.predict`) applies the saved classifiers to every
video, so a new video is predicted without retraining.

Outputs (``<workdir>/classify/``):

* ``models.pt``: ``{"behaviours", "features", "classifier", "models": {seed: state}}`` (the
  classifier's ``state()``, plus ``thresholds`` with a validation share), enough to apply
  the classifiers to new videos; it loads with ``torch.load(..., weights_only=True)``;
* ``history.parquet``: one row per epoch: seed, epoch, steps (optimiser steps run by the
  end of the epoch; a seed's last row is the epoch it stopped at), loss (mean train
  cross-entropy), val_loss (on the validation share; NaN without one), best (the epoch whose
  weights were kept), seconds;
* ``thresholds.parquet``: seed, behaviour, threshold, validation_f1: per-behaviour decision
  thresholds chosen on the validation share (no rows without one)
  (:func:`classifiers.validation.choose_thresholds`), which ``evaluate`` applies for the F1,
  the bouts and the ethogram.

The budget: ``steps: auto`` trains conv1d's epoch schedule on CUDA and at most
:data:`CPU_CLASSIFY_STEPS` steps of it per seed on a CPU (:meth:`ClassifyConfig.total_steps`),
as ``stages.discover`` does with its ``CPU_STEPS``; ``minutes`` optionally limits the wall
time. The manifest's ``info`` records the budget asked for, per seed the resolved
``total_steps``, the ``steps`` run, the epoch it stopped at and the one kept, what stopped it
(``stopped_by``), and ``wall_seconds``.

The behaviours are the names in the train videos' label files plus ``other``, sorted with
``other`` last. A behaviour that only a test video's labels name is not one the classifier
can predict: ``evaluate`` scores it with probability 0 and says so in the report.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.stage import Artifact, Stage

logger = logging.getLogger(__name__)

HISTORY_SCHEMA = pa.schema(
    [
        ("seed", pa.int32()),
        ("epoch", pa.int32()),
        ("steps", pa.int64()),
        ("loss", pa.float64()),
        ("val_loss", pa.float64()),
        ("best", pa.bool_()),
        ("seconds", pa.float64()),
    ]
)
THRESHOLDS_SCHEMA = pa.schema(
    [
        ("seed", pa.int32()),
        ("behaviour", pa.string()),
        ("threshold", pa.float64()),
        ("validation_f1", pa.float64()),
    ]
)


CPU_CLASSIFY_STEPS = 300
"""The most optimiser steps per seed that ``steps: auto`` trains conv1d for on a CPU.

Measured 2026-12-18 12:18-12:22 UTC on a 2-core AMD EPYC without a GPU, shared (load average
5.7-8.3 from ``uptime``), torch's default 2 threads as the stage uses them: one step at the
defaults (batch 128, window 100 at stride 2, channels 128/64/32, 431 features, 7200 train
frames of six videos) took 1.7-2.2 s of wall time (1.1 s of CPU time; with
``OMP_NUM_THREADS=1``, 0.65-0.88 s). The six-video project's schedule is 15 epochs x 57 steps =
855 steps per seed; five seeds in about 5 minutes would be about 30 steps per seed. The cap is
higher: it is the smallest round number that keeps every schedule the project measured or
tests whole, so their figures stand: the demo's conv1d project (1800 train frames, batch 128:
15 steps an epoch x 8 epochs = 120 steps per seed) and the longest test schedule (300 steps:
12 epochs x 25). At the load above it is 35% of the six-video schedule, 42-55 minutes for
five seeds (16-22 with one torch thread); on the same machine with nothing else running
(2026-12-18 19:34 UTC) the five seeds took 614 s, 121-123 s a seed, and the whole ``bkind run``
853 s. For fewer steps on a CPU, set ``steps``."""

STOP_ORDER = ("minutes", "early_stop", "steps", "schedule")
"""What can stop a seed's training, the most telling first: the stage's ``stopped_by`` is the
first of these that stopped any seed (``minutes`` first: it makes the result machine-dependent)."""


@dataclass(frozen=True)
class ClassifyConfig:
    """Settings of the ``classify`` stage (defaults: the CalMS21 baseline).

    Attributes
    ----------
    seeds
        One classifier is trained per seed; metrics are reported as mean +- std over them.
    window, stride
        The classifier sees frames ``t - window .. t + window`` at this stride.
    steps
        conv1d's training budget per seed, in optimiser steps (one per batch of
        ``batch_size`` train frames; :meth:`~classifiers.params.Conv1DParams.steps_per_epoch`).
        A number: exactly that many steps, in ``ceil(steps / steps_per_epoch)`` epochs; the
        last one may be short (it trains on the first batches of its shuffled order and still
        gets its history row and validation loss), and ``epochs`` is then not used. ``auto``
        (default): the epoch schedule, ``epochs x steps_per_epoch``, on CUDA; on a CPU at most
        :data:`CPU_CLASSIFY_STEPS` of it (the full 15-epoch schedule of a six-video project
        takes hours on 2 CPU cores). The choice is by device, never by wall time, so a result
        is the same on every run of that device. Early stopping with ``validation`` still
        applies inside the budget. The manifest records the budget asked for, the resolved
        steps per seed and what stopped each seed. gbm trains ``gbm_iterations`` instead.
    minutes
        A wall-time limit on conv1d's training, over all seeds: each seed may train for an
        equal share, ``minutes / len(seeds)``, so every seed gets a model. It is checked after
        every optimiser step; the step past the share ends that seed's epoch and training, the
        log says so, and the manifest says ``stopped_by: minutes``. It makes the result depend
        on the machine and its load, so it is off unless asked for. ``None`` (default): no
        limit. gbm does not use it.
    epochs, batch_size, lr
        Adam training schedule: ``epochs`` passes over the train frames make the budget of
        ``steps: auto``.
    channels, kernel_size, dropout
        Convolution blocks.
    multilabel
        Independent sigmoid per behaviour (for labels with overlapping behaviours; conv1d only).
    classifier
        ``conv1d``: the CalMS21 1D-conv baseline (the settings above); ``gbm``: gradient-boosted
        trees on windowed features (the ``gbm_`` settings).
    class_weight
        ``balanced``: each behaviour's train frames weigh ``n / (C * n_c)`` in the loss, so a
        rare behaviour counts as much as a common one; ``none``: every frame weighs 1;
        ``auto``: balanced for ``gbm``, none for ``conv1d`` (the papers' protocol).
    gbm_windows
        Half-widths (frames) of the windows whose mean, std and change describe each frame.
    gbm_iterations, gbm_learning_rate, gbm_leaf_nodes
        Boosting iterations (one tree per behaviour each), learning rate and leaves per tree.
    gbm_train_stride
        Train on every n-th labelled frame; seed s starts at frame ``s mod n``, so the seeds
        see different frames.
    validation
        Share of the labelled train frames held out, by whole blocks cut at bout boundaries
        with a guard of one classifier window (:mod:`classifiers.validation`), for early
        stopping (conv1d: the epoch with the lowest validation loss is kept; gbm: boosting
        stops after 10 iterations without improvement) and per-behaviour decision thresholds.
        Each seed draws its own blocks. 0: none (the papers' protocol). Single-label only.
    patience
        conv1d epochs without a lower validation loss before training stops.
    features
        ``"all"`` feature columns, or a list of column-name prefixes to keep
        (e.g. ``["speed", "dist"]``).
    """

    seeds: tuple[int, ...] = (42, 43, 44, 45, 46)
    window: int = 100
    stride: int = 2
    steps: int | Literal["auto"] = "auto"
    minutes: float | None = None
    epochs: int = 15
    batch_size: int = 128
    lr: float = 1e-3
    channels: tuple[int, ...] = (128, 64, 32)
    kernel_size: int = 5
    dropout: float = 0.5
    multilabel: bool = False
    classifier: Literal["conv1d", "gbm"] = "conv1d"
    class_weight: Literal["auto", "balanced", "none"] = "auto"
    gbm_windows: tuple[int, ...] = (8, 32)
    gbm_iterations: int = 100
    gbm_learning_rate: float = 0.1
    gbm_leaf_nodes: int = 15
    gbm_train_stride: int = 2
    validation: float = 0.0
    patience: int = 3
    features: Literal["all"] | tuple[str, ...] = "all"

    def balanced(self) -> bool:
        """Whether the loss weighs behaviours by the inverse of their train frames."""
        if self.class_weight == "auto":
            return self.classifier == "gbm"
        return self.class_weight == "balanced"

    def conv1d_params(self):
        """The :class:`~classifiers.params.Conv1DParams` of these settings."""
        from classifiers.params import Conv1DParams

        return Conv1DParams(
            window=self.window,
            stride=self.stride,
            channels=tuple(self.channels),
            kernel_size=self.kernel_size,
            dropout=self.dropout,
            epochs=self.epochs,
            batch_size=self.batch_size,
            lr=self.lr,
            multilabel=self.multilabel,
            class_weight="balanced" if self.balanced() else "none",
        )

    def total_steps(self, steps_per_epoch: int, device: str) -> int:
        """conv1d's training budget per seed in steps, ``steps`` resolved for ``device``.

        Parameters
        ----------
        steps_per_epoch
            Steps in one pass over the seed's train frames.
        device
            ``cpu`` or ``cuda``.

        Returns
        -------
        ``steps`` when it is a number; for ``auto``, ``epochs x steps_per_epoch``, on a CPU at
        most :data:`CPU_CLASSIFY_STEPS`.
        """
        if self.steps != "auto":
            return self.steps
        schedule = self.epochs * steps_per_epoch
        return schedule if device == "cuda" else min(schedule, CPU_CLASSIFY_STEPS)

    def gbm_params(self):
        """The :class:`~classifiers.params.GBMParams` of these settings."""
        from classifiers.params import GBMParams

        return GBMParams(
            windows=tuple(self.gbm_windows),
            max_iter=self.gbm_iterations,
            learning_rate=self.gbm_learning_rate,
            max_leaf_nodes=self.gbm_leaf_nodes,
            class_weight="balanced" if self.balanced() else "none",
            train_stride=self.gbm_train_stride,
        )

    def validate(self) -> None:
        """Check the chosen classifier's settings when the project loads."""
        if not 0 <= self.validation < 1:
            raise ValueError(f"validation: must be in [0, 1), got {self.validation}")
        if self.validation and self.multilabel:
            raise ValueError("validation: a validation share is for single-label behaviours")
        if self.patience < 1:
            raise ValueError(f"patience: must be >= 1, got {self.patience}")
        if self.steps != "auto" and self.steps < 1:
            raise ValueError(f"steps: must be >= 1 or auto, got {self.steps}")
        if self.minutes is not None and self.minutes <= 0:
            raise ValueError(f"minutes: must be positive, got {self.minutes}")
        if self.classifier == "gbm":
            if self.multilabel:
                raise ValueError("multilabel: is for classifier: conv1d only")
            self.gbm_params()
        else:
            self.conv1d_params()


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    return [video.labels] if video.labels is not None else []


def train_videos(project: Project) -> list[VideoSpec]:
    """The videos classify reads: the train videos with labels, in project order."""
    return [v for v in project.split("train") if v.labels is not None]


STAGE = Stage(
    name="classify",
    upstream=("features",),
    per_video=False,
    config=ClassifyConfig,
    artifacts=(
        Artifact("history", HISTORY_SCHEMA, per_video=False),
        Artifact("thresholds", THRESHOLDS_SCHEMA, per_video=False),
        Artifact("models", None, per_video=False, filename="models.pt"),
    ),
    run="stages.classify:run",
    code=(
        "stages.classify",
        "classifiers.conv1d",
        "classifiers.features",
        "classifiers.balance",
        "classifiers.params",
        "classifiers.gbm",
        "classifiers.streaming",
        "classifiers.validation",
        "evaluation.metrics",
        "pipeline.labels",
    ),
    videos=train_videos,
    inputs=_inputs,
    description="behaviour classifiers (1D-conv or boosted trees), trained on the labelled "
    "train videos",
)


def _trainer(cfg: ClassifyConfig):
    """``fit(features, targets, n_classes, seed, device, validation)`` and the window guard."""
    if cfg.classifier == "gbm":
        from classifiers.gbm import train_gbm

        gbm = cfg.gbm_params()

        def fit_gbm(x, y, c, seed, _device, validation):
            return train_gbm(x, y, c, gbm, seed=seed, validation=validation)

        return fit_gbm, gbm.margin
    from classifiers.conv1d import train_conv1d

    conv = cfg.conv1d_params()
    share = None if cfg.minutes is None else cfg.minutes / len(cfg.seeds)

    def fit_conv1d(x, y, c, seed, device, validation):
        # The frames train_conv1d trains on: every frame (multi-label) or the labelled ones.
        n = sum(len(t) if cfg.multilabel else int((t >= 0).sum()) for t in y)
        spe = conv.steps_per_epoch(n)
        steps = cfg.total_steps(spe, device)
        if cfg.steps == "auto" and steps < cfg.epochs * spe:
            logger.info(
                "classify seed %d: steps auto on %s: %d steps, not the %d of %d epochs x %d "
                "(set steps for more)",
                seed,
                device,
                steps,
                cfg.epochs * spe,
                cfg.epochs,
                spe,
            )
        return train_conv1d(
            x,
            y,
            c,
            conv,
            seed=seed,
            device=device,
            validation=validation,
            patience=cfg.patience,
            steps=steps,
            minutes=share,
        )

    return fit_conv1d, conv.window


def run(ctx) -> None:
    """Train one classifier per seed on the labelled train videos; save them in ``models.pt``."""
    import pandas as pd
    import torch

    from classifiers.features import feature_matrix
    from pipeline.labels import (
        OTHER,
        RESERVED,
        behaviour_vocabulary,
        labels_to_targets,
        read_labels,
    )
    from pipeline.store import atomic_path

    cfg = ctx.config
    if not cfg.seeds:
        raise BkindError(f"{ctx.project.path}: stages.classify.seeds: give at least one seed")
    fit, guard = _trainer(cfg)
    if cfg.classifier == "gbm" and (cfg.steps != "auto" or cfg.minutes is not None):
        logger.warning("classify: steps and minutes are conv1d's budget; gbm trains gbm_iterations")
    for v in ctx.project.split("train"):
        if v.labels is None:
            logger.warning("train video %s has no labels; it is not used for training", v.id)
    if not ctx.videos:
        raise BkindError(
            f"{ctx.project.path}: classify needs labels for at least one train video "
            "(videos[].labels)"
        )

    videos, columns = [], None
    for v in ctx.videos:
        feats = feature_matrix(
            ctx.read_frame("features", "", v.id),
            cfg.features,
            str(ctx.upstream_path("features", "", v.id)),
        )
        if columns is None:
            columns = feats.columns
        elif feats.columns != columns:
            diff = sorted(set(feats.columns) ^ set(columns))
            raise BkindError(
                f"{feats.source}: feature columns differ from the other videos': {diff[:5]}"
            )
        videos.append((v, feats, read_labels(v)))

    behaviours = behaviour_vocabulary(n for *_, labels in videos for n in labels["behavior"])
    clash = sorted(set(behaviours) & set(RESERVED))
    if clash:
        raise BkindError(f"behaviour names {clash} are reserved column names of the predict table")

    train_x, train_y = [], []
    for v, feats, labels in videos:
        y = labels_to_targets(
            labels, feats.full, behaviours, multilabel=cfg.multilabel, source=str(v.labels)
        )
        if not cfg.multilabel and len(feats.rows) < len(feats.full):
            gap = np.ones(len(feats.full), bool)
            gap[feats.rows] = False
            y[gap] = -1  # frames without features are not trained on
        train_x.append(feats.values)
        train_y.append(y)
    counts = (
        np.concatenate(train_y).sum(axis=0)
        if cfg.multilabel
        else np.bincount(
            np.concatenate(train_y)[np.concatenate(train_y) >= 0], minlength=len(behaviours)
        )
    )
    for b, n in zip(behaviours, counts, strict=True):
        if n == 0:
            logger.warning("behaviour %r has no train frame; the classifier cannot learn it", b)
    n_train = sum(len(x) for x in train_x)
    logger.info(
        "classify: %d train frames x %d features, behaviours %s, seeds %s",
        n_train,
        len(columns),
        behaviours,
        list(cfg.seeds),
    )

    from classifiers.validation import choose_thresholds, split_validation

    history, models, thresholds, runs = [], {}, [], {}
    started = time.perf_counter()
    other = behaviours.index(OTHER) if OTHER in behaviours else None
    for seed in cfg.seeds:
        fit_y, val = train_y, None
        if cfg.validation:
            try:
                fit_y, val = split_validation(train_y, cfg.validation, guard, int(seed))
            except BkindError as exc:
                raise BkindError(f"{ctx.project.path}: stages.classify.validation: {exc}") from exc
        clf = fit(train_x, fit_y, len(behaviours), int(seed), ctx.device, val)
        history.extend(clf.history)
        if cfg.classifier == "conv1d":
            runs[int(seed)] = clf.info
        models[int(seed)] = clf.state()
        if val is not None:
            # Thresholds are chosen on the held-out frames' predictions (the train videos
            # only; each video is predicted on its own, so this is what predict writes).
            probs = clf.predict_proba(train_x, device=ctx.device)
            held = [v >= 0 for v in val]
            y_val = np.concatenate([v[h] for v, h in zip(val, held, strict=True)])
            p_val = np.concatenate([p[h] for p, h in zip(probs, held, strict=True)])
            cut, f1 = choose_thresholds(y_val, p_val, other)
            models[int(seed)]["thresholds"] = cut.tolist()
            thresholds += [
                (int(seed), b, float(cut[c]), float(f1[c])) for c, b in enumerate(behaviours)
            ]
            logger.info(
                "classify seed %s: %d validation frames; thresholds %s",
                seed,
                len(y_val),
                {b: round(float(cut[c]), 3) for c, b in enumerate(behaviours) if c != other},
            )

    ctx.write_table("history", pd.DataFrame(history, columns=HISTORY_SCHEMA.names))
    # Always written (empty without a validation share), so no earlier run's thresholds linger.
    ctx.write_table(
        "thresholds",
        pd.DataFrame(thresholds, columns=["seed", "behaviour", "threshold", "validation_f1"]),
    )
    path = ctx.path("models")
    with atomic_path(path) as tmp:
        torch.save(
            {
                "behaviours": behaviours,
                "features": columns,
                # The column selection, so that predict selects a video's columns the same way.
                "selection": cfg.features if cfg.features == "all" else list(cfg.features),
                "classifier": cfg.classifier,
                "models": models,
            },
            tmp,
        )
    ctx.record_file(path)
    epoch_s = [h["seconds"] for h in history]
    ctx.info.update(
        {
            "behaviours": behaviours,
            "n_features": len(columns),
            "n_train_frames": n_train,
            "classifier": cfg.classifier,
            "class_weight": "balanced" if cfg.balanced() else "none",
            "validation": cfg.validation,
            "epochs_kept": {int(h["seed"]): int(h["epoch"]) for h in history if h["best"]},
            "seconds_per_epoch": float(np.mean(epoch_s)),
            "wall_seconds": round(time.perf_counter() - started, 2),
        }
    )
    if runs:
        ctx.info.update(_budget_info(cfg, runs))
        if ctx.info["stopped_by"] == "minutes":
            logger.info(
                "classify: stopped by the %g-minute limit (%.3g minutes for each of %d seeds): "
                "steps run %s of %s; a larger minutes, or none, trains further",
                cfg.minutes,
                cfg.minutes / len(cfg.seeds),
                len(cfg.seeds),
                ctx.info["steps"],
                ctx.info["total_steps"],
            )


def _budget_info(cfg: ClassifyConfig, runs: dict[int, dict]) -> dict:
    """The manifest's record of conv1d's budget: asked for, resolved and run, per seed."""
    reasons = {seed: r["stopped_by"] for seed, r in runs.items()}
    return {
        "budget": {"steps": cfg.steps, "minutes": cfg.minutes},
        "total_steps": {seed: r["total_steps"] for seed, r in runs.items()},
        "steps": {seed: r["steps"] for seed, r in runs.items()},
        "epochs_stopped": {seed: r["epoch"] for seed, r in runs.items()},
        "stopped_by": next(s for s in STOP_ORDER if s in reasons.values()),
        "stopped_by_seed": reasons,
    }
