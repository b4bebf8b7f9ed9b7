"""The ``predict`` stage: the trained behaviour classifiers applied to one video.

A per-video stage. It reads ``classify/models.pt`` (every seed's classifier, as saved by
:mod:`stages.classify`) and the video's ``features`` table, rebuilds each seed's classifier
from its saved state and writes the per-frame behaviour probabilities. It never trains, so
a video added to a trained project is segmented, featurised and predicted on its own, while
``discover`` and ``classify`` stay fresh; only a change to their train inputs retrains them.
Every video is predicted, the train videos too (``evaluate`` never scores those).

Output (``<workdir>/predict/``): ``<video>.parquet`` with video_id, frame int32, seed int32
and one float32 probability column per behaviour (named after the behaviour; ``other``
included, the order of ``models.pt``'s ``behaviours``), one row per features-table frame and
seed, seeds in the order they were trained. The features are handled exactly as in training
(:func:`classifiers.features.feature_matrix`): the same columns, and a gap in the frame numbers
becomes NaN rows, which the classifiers treat as missing values.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pyarrow as pa

from pipeline.errors import BkindError
from pipeline.stage import Artifact, Stage

logger = logging.getLogger(__name__)

PREDICT_SCHEMA = pa.schema([("video_id", pa.string()), ("frame", pa.int32()), ("seed", pa.int32())])


@dataclass(frozen=True)
class PredictConfig:
    """Settings of the ``predict`` stage.

    Attributes
    ----------
    batch_size
        Frames per forward pass of the 1D-conv classifier (memory on the device: each frame
        is a window of ``2 window / stride + 1`` steps of every feature); boosted trees
        predict in fixed chunks and ignore it.
    """

    batch_size: int = 1024

    def validate(self) -> None:
        """A batch holds at least one frame."""
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")


STAGE = Stage(
    name="predict",
    upstream=("features", "classify"),
    per_video=True,
    config=PredictConfig,
    artifacts=(Artifact("", PREDICT_SCHEMA, extra_columns=pa.float32()),),
    run="stages.predict:run",
    code=(
        "stages.predict",
        "classifiers.features",
        "classifiers.conv1d",
        "classifiers.gbm",
        "classifiers.params",
    ),
    description="the trained classifiers applied to each video: per-frame behaviour "
    "probabilities (no training)",
)


def load_classifiers(path) -> tuple[dict, dict]:
    """``models.pt`` and its classifiers rebuilt from their states, ``{seed: classifier}``.

    The file is read with ``torch.load(weights_only=True)``: it holds tensors and plain
    containers only, so no code is run.
    """
    import torch

    blob = torch.load(path, map_location="cpu", weights_only=True)
    kind = blob.get("classifier")
    if kind == "gbm":
        from classifiers.gbm import GBMClassifier as cls
    elif kind == "conv1d":
        from classifiers.conv1d import Conv1DClassifier as cls
    else:
        raise BkindError(f"{path}: unknown classifier {kind!r} (re-run classify)")
    return blob, {int(seed): cls.from_state(state) for seed, state in blob["models"].items()}


def run(ctx) -> None:
    """Predict every frame of one video with every seed's classifier."""
    import numpy as np

    from classifiers.features import feature_matrix

    models_path = ctx.upstream_path("classify", "models")
    blob, classifiers = load_classifiers(models_path)
    behaviours, trained = list(blob["behaviours"]), list(blob["features"])
    feats = feature_matrix(
        ctx.read_frame("features", "", ctx.video.id),
        blob["selection"],
        str(ctx.upstream_path("features", "", ctx.video.id)),
    )
    if feats.columns != trained:
        diff = sorted(set(feats.columns) ^ set(trained))
        raise BkindError(
            f"{feats.source}: feature columns differ from the ones the classifiers were trained "
            f"on ({models_path}): {diff[:5]}"
        )
    seeds = list(classifiers)
    n = len(feats.frames)
    stacked = []
    for seed in seeds:
        clf = classifiers[seed]
        kwargs = {"batch_size": ctx.config.batch_size} if blob["classifier"] == "conv1d" else {}
        (probs,) = clf.predict_proba([feats.values], device=ctx.device, **kwargs)
        stacked.append(probs[feats.rows])
    table = {
        "video_id": pa.array([ctx.video.id] * (n * len(seeds)), pa.string()),
        "frame": pa.array(np.tile(feats.frames, len(seeds)).astype(np.int32)),
        "seed": pa.array(np.repeat(np.asarray(seeds, np.int32), n)),
    }
    probs = np.concatenate(stacked).astype(np.float32)
    for c, b in enumerate(behaviours):
        table[b] = pa.array(probs[:, c])
    ctx.write_table("", pa.table(table))
    ctx.info.update({"behaviours": behaviours, "seeds": seeds, "frames": n})
    logger.info(
        "predict %s: %d frames, seeds %s, classifier %s", ctx.video.id, n, seeds, blob["classifier"]
    )
