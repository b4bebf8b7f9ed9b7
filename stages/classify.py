"""The ``classify`` stage: the 1D-conv behaviour classifier, trained on the train split.

A global stage. It reads the ``features`` table of every video and the behaviour labels of
the videos that have them (project inputs), trains
:class:`~classifiers.conv1d.Conv1DClassifier` on the labelled train videos once per seed,
and predicts every frame of every video.

Outputs (``<workdir>/classify/``):

* ``<video>.parquet``: video_id, frame int32, seed int32 and one float32 probability column
  per behaviour (named after the behaviour; ``other`` included), one row per frame and seed;
* ``history.parquet``: seed, epoch, loss (mean train cross-entropy), seconds;
* ``models.pt``: ``{"behaviours", "features", "models": {seed: Conv1DClassifier.state()}}``,
  enough to apply the classifiers to new videos.

The behaviours are the names in all label files (train and test) plus ``other``, sorted with
``other`` last; a behaviour with no train frame is warned about (the classifier cannot learn
it). Predictions on train videos are written for completeness but never scored as test
results (``evaluate`` scores the test split only).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.stage import Artifact, Stage

logger = logging.getLogger(__name__)

RESERVED = ("video_id", "frame", "seed")
"""Columns of the classify table that are not behaviour probabilities."""

CLASSIFY_SCHEMA = pa.schema(
    [("video_id", pa.string()), ("frame", pa.int32()), ("seed", pa.int32())]
)
HISTORY_SCHEMA = pa.schema(
    [
        ("seed", pa.int32()),
        ("epoch", pa.int32()),
        ("loss", pa.float64()),
        ("seconds", pa.float64()),
    ]
)


@dataclass(frozen=True)
class ClassifyConfig:
    """Settings of the ``classify`` stage (defaults: the CalMS21 baseline).

    Attributes
    ----------
    seeds
        One classifier is trained per seed; metrics are reported as mean +- std over them.
    window, stride
        The classifier sees frames ``t - window .. t + window`` at this stride.
    epochs, batch_size, lr
        Adam training schedule.
    channels, kernel_size, dropout
        Convolution blocks.
    multilabel
        Independent sigmoid per behaviour (for labels with overlapping behaviours).
    features
        ``"all"`` feature columns, or a list of column-name prefixes to keep
        (e.g. ``["speed", "dist"]``).
    """

    seeds: tuple[int, ...] = (42, 43, 44, 45, 46)
    window: int = 100
    stride: int = 2
    epochs: int = 15
    batch_size: int = 128
    lr: float = 1e-3
    channels: tuple[int, ...] = (128, 64, 32)
    kernel_size: int = 5
    dropout: float = 0.5
    multilabel: bool = False
    features: Literal["all"] | tuple[str, ...] = "all"


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    return [video.labels] if video.labels is not None else []


STAGE = Stage(
    name="classify",
    upstream=("features",),
    per_video=False,
    config=ClassifyConfig,
    artifacts=(
        Artifact("", CLASSIFY_SCHEMA, per_video=True, extra_columns=pa.float32()),
        Artifact("history", HISTORY_SCHEMA, per_video=False),
        Artifact("models", None, per_video=False, filename="models.pt"),
    ),
    run="stages.classify:run",
    code=("stages.classify", "classifiers.conv1d", "evaluation.metrics"),
    inputs=_inputs,
    description="1D-conv behaviour classifier: per-frame behaviour probabilities",
)


def read_labels(video: VideoSpec):
    """The labels of ``video`` (contract: video_id, frame, behavior) as a DataFrame.

    Rows of other videos in the same file are ignored; a file with rows but none for this
    video is an error (a mislabelled ``labels:`` entry would otherwise read as all 'other').

    Returns
    -------
    pandas.DataFrame or None
        Columns ``frame`` (int64) and ``behavior`` (str); None when the video has no labels.
    """
    from pipeline.store import read_table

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


def feature_columns(columns: list[str], selection: str | tuple[str, ...], source: str) -> list[str]:
    """The feature columns of a features table, filtered by ``selection`` (see the config)."""
    cols = [c for c in columns if c not in ("video_id", "frame")]
    if selection != "all":
        cols = [c for c in cols if c.startswith(tuple(selection))]
        if not cols:
            raise BkindError(f"{source}: no feature column starts with any of {list(selection)}")
    if not cols:
        raise BkindError(f"{source}: features table has no feature column")
    return cols


def _contiguous(frames: np.ndarray, values: np.ndarray, source: str):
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


def run(ctx) -> None:
    """Train one classifier per seed on the train videos and predict every video."""
    import pandas as pd
    import torch

    from classifiers.conv1d import Conv1DParams, train_conv1d
    from evaluation.metrics import behaviour_vocabulary, labels_to_targets
    from pipeline.store import atomic_path

    cfg = ctx.config
    params = Conv1DParams(
        window=cfg.window,
        stride=cfg.stride,
        channels=tuple(cfg.channels),
        kernel_size=cfg.kernel_size,
        dropout=cfg.dropout,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        multilabel=cfg.multilabel,
    )
    if not cfg.seeds:
        raise BkindError(f"{ctx.project.path}: stages.classify.seeds: give at least one seed")

    videos, columns = [], None
    for v in ctx.videos:
        source = str(ctx.upstream_path("features", "", v.id))
        df = ctx.read_frame("features", "", v.id).sort_values("frame")
        cols = feature_columns(list(df.columns), cfg.features, source)
        if columns is None:
            columns = cols
        elif cols != columns:
            diff = sorted(set(cols) ^ set(columns))
            raise BkindError(f"{source}: feature columns differ from the other videos': {diff[:5]}")
        frames = df["frame"].to_numpy(np.int64)
        full, values, rows = _contiguous(frames, df[columns].to_numpy(np.float32), source)
        videos.append((v, full, values, rows, frames, read_labels(v)))

    names = [n for *_, labels in videos if labels is not None for n in labels["behavior"]]
    behaviours = behaviour_vocabulary(names)
    clash = sorted(set(behaviours) & set(RESERVED))
    if clash:
        raise BkindError(f"behaviour names {clash} are reserved column names of the classify table")

    train_x, train_y = [], []
    for v, full, values, rows, _, labels in videos:
        if v.split != "train":
            continue
        if labels is None:
            logger.warning("train video %s has no labels; it is not used for training", v.id)
            continue
        y = labels_to_targets(
            labels, full, behaviours, multilabel=cfg.multilabel, source=str(v.labels)
        )
        if not cfg.multilabel and len(rows) < len(full):
            gap = np.ones(len(full), bool)
            gap[rows] = False
            y[gap] = -1  # frames without features are not trained on
        train_x.append(values)
        train_y.append(y)
    if not train_x:
        raise BkindError(
            f"{ctx.project.path}: classify needs labels for at least one train video "
            "(videos[].labels)"
        )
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

    preds: list[list[np.ndarray]] = [[] for _ in videos]
    history, models = [], {}
    for seed in cfg.seeds:
        clf = train_conv1d(
            train_x, train_y, len(behaviours), params, seed=int(seed), device=ctx.device
        )
        history.extend(clf.history)
        models[int(seed)] = clf.state()
        probs = clf.predict_proba([values for _, _, values, *_ in videos], device=ctx.device)
        for i, p in enumerate(probs):
            preds[i].append(p[videos[i][3]])

    for i, (v, _, _, _, frames, _) in enumerate(videos):
        n = len(frames)
        table = {
            "video_id": pa.array([v.id] * (n * len(cfg.seeds)), pa.string()),
            "frame": pa.array(np.tile(frames, len(cfg.seeds)).astype(np.int32)),
            "seed": pa.array(np.repeat(np.asarray(cfg.seeds, np.int32), n)),
        }
        stacked = np.concatenate(preds[i]).astype(np.float32)
        for c, b in enumerate(behaviours):
            table[b] = pa.array(stacked[:, c])
        ctx.write_table("", pa.table(table), v.id)

    ctx.write_table("history", pd.DataFrame(history))
    path = ctx.path("models")
    with atomic_path(path) as tmp:
        torch.save({"behaviours": behaviours, "features": columns, "models": models}, tmp)
    ctx.record_file(path)
    epoch_s = [h["seconds"] for h in history]
    ctx.info.update(
        {
            "behaviours": behaviours,
            "n_features": len(columns),
            "n_train_frames": n_train,
            "seconds_per_epoch": float(np.mean(epoch_s)),
        }
    )
