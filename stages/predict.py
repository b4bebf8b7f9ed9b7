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

Memory does not grow with the video: the features table is read :data:`CHUNK_FRAMES` rows at a
time (its ``frame`` column and the trained feature columns only), each classifier predicts the
rows as they come, holding only its current block of frames and the context its windows read
on either side (:mod:`classifiers.streaming`), and the rows are written as they are predicted.
The table is identical, to the bit, to the whole video's prediction
(:meth:`~classifiers.conv1d.Conv1DClassifier.predict_proba`). A features table whose frames
are out of order (the features stage never writes one) is read whole, to be sorted.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.errors import BkindError
from pipeline.stage import Artifact, Stage

logger = logging.getLogger(__name__)

PREDICT_SCHEMA = pa.schema([("video_id", pa.string()), ("frame", pa.int32()), ("seed", pa.int32())])
CHUNK_FRAMES = 4096
"""Features-table rows read at once, and about the rows of one row group of the output."""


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
        "classifiers.streaming",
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
    """Predict every frame of one video with every seed's classifier, in bounded memory.

    The features table is read in batches of :data:`CHUNK_FRAMES` rows, once per seed (the
    table's rows are seed by seed), and only its ``frame`` column and the trained feature
    columns; each seed's classifier predicts them as they come
    (:meth:`~classifiers.conv1d.Conv1DClassifier.predict_stream`) and the rows are written
    as they are predicted, in row groups of about :data:`CHUNK_FRAMES` rows.
    """
    import pyarrow.parquet as pq

    from classifiers.features import feature_chunks, feature_columns, feature_matrix, frame_span

    models_path = ctx.upstream_path("classify", "models")
    blob, classifiers = load_classifiers(models_path)
    behaviours, trained = list(blob["behaviours"]), list(blob["features"])
    vid = ctx.video.id
    source = str(ctx.upstream_path("features", "", vid))

    def read(columns: list[str]):
        return ctx.iter_table("features", "", vid, columns=columns, batch_rows=CHUNK_FRAMES)

    frames = read(["frame"])  # the file and its schema are checked here
    columns = feature_columns(pq.read_schema(source).names, blob["selection"], source)
    span = frame_span((t.column("frame").to_numpy().astype(np.int64) for t in frames), source)
    whole = None
    if span is None:  # frames out of order: only the whole table can be sorted
        whole = feature_matrix(ctx.read_frame("features", "", vid), blob["selection"], source)
    if columns != trained:
        diff = sorted(set(columns) ^ set(trained))
        raise BkindError(
            f"{source}: feature columns differ from the ones the classifiers were trained "
            f"on ({models_path}): {diff[:5]}"
        )
    first = span.first if whole is None else int(whole.full[0])
    kwargs = {"batch_size": ctx.config.batch_size} if blob["classifier"] == "conv1d" else {}
    seeds = list(classifiers)
    with ctx.table_writer("") as writer:
        for seed in seeds:
            if whole is None:
                batches = (t.to_pandas() for t in read(["frame", *trained]))
                chunks = feature_chunks(batches, trained, first, source)
            else:
                chunks = iter([(whole.frames, whole.values)])
            parts, rows = [], 0
            for part in predict_frames(classifiers[seed], chunks, first, ctx.device, **kwargs):
                parts.append(part)
                rows += len(part[0])
                if rows >= CHUNK_FRAMES:
                    writer.write(_rows(vid, seed, parts, behaviours))
                    parts, rows = [], 0
            if parts:
                writer.write(_rows(vid, seed, parts, behaviours))
    n = span.count if whole is None else len(whole.frames)
    ctx.info.update({"behaviours": behaviours, "seeds": seeds, "frames": n})
    logger.info("predict %s: %d frames, seeds %s, classifier %s", vid, n, seeds, blob["classifier"])


def predict_frames(
    clf, chunks: Iterator[tuple[np.ndarray, np.ndarray]], first: int, device: str, **kwargs
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """One classifier's probabilities of a video's frames, from its features in chunks.

    ``chunks``: :func:`classifiers.features.feature_chunks` of a video whose first frame is
    ``first``. Yields ``(frames, probabilities)``: the features table's frames in order and
    their ``(k, C)`` probabilities; the NaN rows of the gaps are predicted (they are in the
    other frames' windows) and left out, as in the whole video's prediction.
    """
    waiting: list[np.ndarray] = []  # frame numbers handed to the classifier, not yet predicted

    def rows() -> Iterator[np.ndarray]:
        for frames, values in chunks:
            waiting.append(frames)
            yield values

    done = first  # the frame of the classifier's next output row
    for probs in clf.predict_stream(rows(), device=device, **kwargs):
        pending = np.concatenate(waiting)
        k = int(np.searchsorted(pending, done + len(probs)))
        waiting[:] = [pending[k:]]
        yield pending[:k], probs[pending[:k] - done]
        done += len(probs)


def _rows(vid: str, seed: int, parts: list[tuple[np.ndarray, np.ndarray]], behaviours) -> pa.Table:
    """The predict table's rows of one seed's ``(frames, probabilities)`` parts."""
    frames = np.concatenate([f for f, _ in parts])
    probs = np.concatenate([p for _, p in parts]).astype(np.float32)
    table = {
        "video_id": pa.array([vid] * len(frames), pa.string()),
        "frame": pa.array(frames.astype(np.int32)),
        "seed": pa.array(np.full(len(frames), seed, np.int32)),
    }
    for c, b in enumerate(behaviours):
        table[b] = pa.array(probs[:, c])
    return pa.table(table)
