"""The ``heatmaps`` stage function: stream a video through the trained model, in batches.

Frames (:func:`pipeline.video.iter_frames`) and label maps (:func:`pipeline.masks.iter_masks`)
are read one at a time and grouped into batches of ``batch_size``; each batch's rows are
written as one Parquet row group. Nothing grows with the video's length, so memory stays
bounded (see ``benchmarks/heatmaps_throughput.py``).

The fast path (all of it also correct on a CPU): a background thread decodes up to
``prefetch`` batches ahead (:func:`prefetched`; OpenCV's video and PNG decoders release the
GIL, so decoding runs in parallel with the model, and no frame is copied between processes),
and for a crop model also makes each frame's area-reduced copy there (:func:`with_reductions`:
on a 1024 px frame that reduction costs as much as the model's forward pass on its crops); on
CUDA the network runs under bf16 autocast (``precision``) in the channels_last layout, and
optionally compiled (``compile``). The stage records its frames per second and how long it
waited for decoded input (``input_wait_seconds``: near 0 means decoding keeps up).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import closing
from itertools import islice
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa

from pipeline.errors import BkindError
from pipeline.masks import iter_masks
from pipeline.progress import progress
from pipeline.stage import StageContext
from pipeline.store import ArtifactError
from pipeline.video import iter_frames, probe
from stages.heatmaps import FLAG_ABSENT, FLAG_MASK_TOO_SMALL, HeatmapsConfig

log = logging.getLogger(__name__)

T = TypeVar("T")

VALUE_COLUMNS = ("x", "y", "confidence", "var_x", "var_y", "cov_xy")


def paired_batches(
    video_path: Path, masks_path: Path, batch_size: int
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Yield ``(frame_indices, frames (B, H, W, 3) uint8, label_maps (B, H, W))`` batches.

    Frames and masks are paired by position and checked by index and size; a video with more
    or fewer frames than its masks table is an error naming both files.
    """
    frames = iter_frames(video_path)
    masks = iter_masks(masks_path)
    done = 0
    while True:
        chunk_f = list(islice(frames, batch_size))
        chunk_m = list(islice(masks, batch_size))
        if len(chunk_f) < len(chunk_m):
            raise ArtifactError(
                f"{masks_path}: has more rows than the video {video_path} has frames "
                f"({done + len(chunk_f)}); the masks were made from another video"
            )
        if len(chunk_m) < len(chunk_f):
            raise ArtifactError(
                f"{masks_path}: ends after {done + len(chunk_m)} frames, but the video "
                f"{video_path} has more; the masks were made from another video"
            )
        if not chunk_f:
            return
        done += len(chunk_f)
        for (fi, img), (mi, lab) in zip(chunk_f, chunk_m, strict=True):
            if fi != mi:
                raise ArtifactError(
                    f"{masks_path}: row for frame {mi} where frame {fi} was expected"
                )
            if lab.shape != img.shape[:2]:
                raise ArtifactError(
                    f"{masks_path}: frame {mi}: label map is {lab.shape[1]}x{lab.shape[0]}, "
                    f"the video frame {img.shape[1]}x{img.shape[0]}"
                )
        yield (
            np.array([f for f, _ in chunk_f], dtype=np.int32),
            np.stack([img for _, img in chunk_f]),
            np.stack([lab for _, lab in chunk_m]),
        )


def with_reductions(
    batches: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], model_config: dict
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, list[dict] | None]]:
    """``batches`` with each frame's area-reduced copy for the model's crops (``None`` when the
    model reads whole frames): made where the batches are, in the decoding thread."""
    from stages.discover.geometry import reduce_frame

    crop = model_config.get("input") == "crop"
    size, crop_size = int(model_config["image_size"]), model_config.get("crop_size")
    for frames, images, labels in batches:
        reduced = [reduce_frame(img, float(crop_size), size) for img in images] if crop else None
        yield frames, images, labels, reduced


class _Failure:
    """An exception raised in the decode thread, carried to the consumer."""

    def __init__(self, exc: BaseException):
        self.exc = exc


_DONE = object()


def prefetched(items: Iterable[T], depth: int) -> Iterator[T]:
    """The items of ``items``, produced up to ``depth`` ahead by a background thread.

    The order is kept; an exception raised while producing is raised here, at the item where
    it happened. When the consumer stops early (``break``, an error, or closing this
    generator), the thread stops too. ``depth`` 0 iterates in the calling thread.
    """
    if depth <= 0:
        yield from items
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        it = iter(items)
        try:
            for item in it:
                if not put(item):
                    return
        except BaseException as exc:  # anything, or the consumer would wait forever
            put(_Failure(exc))
            return
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
        put(_DONE)

    worker = threading.Thread(target=produce, name="heatmaps-decode", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item
    finally:
        stop.set()
        worker.join()


def autocast_dtype(precision: str, device: str):
    """The autocast dtype of ``precision`` on ``device`` (``None``: fp32)."""
    import torch

    if device != "cuda" or precision == "fp32":
        return None
    if torch.cuda.is_bf16_supported():
        return torch.bfloat16
    if precision == "bf16":
        raise BkindError(
            f"stages.heatmaps.precision: bf16, but {torch.cuda.get_device_name()} does not "
            "support bf16; use precision: fp32 (or auto)"
        )
    return None


def prepare_model(model, device: str, cfg: HeatmapsConfig):
    """The eval-mode model in the layout (and, if asked, compiled) for the fast path."""
    import torch

    model.eval()
    if device == "cuda" and cfg.channels_last:
        # The input is channels_last already: a (B, H, W, 3) array permuted to (B, 3, H, W).
        model = model.to(memory_format=torch.channels_last)
    if cfg.compile:
        # predict() calls model.keypoints, not forward: compile that method.
        model.keypoints = torch.compile(model.keypoints)
    return model


def rows_table(
    video_id: str,
    frames: np.ndarray,
    pred: dict[str, np.ndarray],
    in_mask: np.ndarray | None = None,
) -> pa.Table:
    """The contract rows (frame, agent, keypoint order) for one batch of predictions.

    ``pred`` is :func:`stages.discover.inference.predict`'s output: (B, N, K) arrays
    ``x y confidence var_x var_y cov_xy``, a (B, N) bool ``present`` and the (N,) agent ids
    ``agents`` (slots 1..N, or 0 for the whole-frame keypoints of ``masking: none``). Values
    of absent agents become NaN and get :data:`FLAG_ABSENT`; ``in_mask`` (B, N) bool says which
    agents have pixels in the original label map (read for absent agents only), so an absent
    agent that does gets :data:`FLAG_MASK_TOO_SMALL` as well.
    """
    b, n, k = np.shape(pred["x"])
    agents = np.asarray(pred["agents"], dtype=np.int16).reshape(n)
    present = np.asarray(pred["present"], dtype=bool).reshape(b, n)
    absent = np.broadcast_to(~present[:, :, None], (b, n, k))
    cols: dict[str, pa.Array] = {
        "video_id": pa.array([video_id] * (b * n * k), pa.string()),
        "frame": pa.array(np.repeat(frames.astype(np.int32), n * k)),
        "agent": pa.array(np.tile(np.repeat(agents, k), b)),
        "keypoint": pa.array(np.tile(np.arange(k, dtype=np.int16), b * n)),
    }
    for name in VALUE_COLUMNS:
        values = np.asarray(pred[name], dtype=np.float32).reshape(b, n, k)
        cols[name] = pa.array(np.where(absent, np.float32(np.nan), values).ravel())
    flags = np.where(~present, FLAG_ABSENT, 0)
    if in_mask is not None:
        flags |= np.where(~present & in_mask, FLAG_MASK_TOO_SMALL, 0)
    cols["flags"] = pa.array(np.repeat(flags.astype(np.int32).ravel(), k))
    return pa.table(cols)


def run(ctx: StageContext) -> None:
    """Predict keypoints for every frame of ``ctx.video`` and write the heatmaps table."""
    import torch

    from stages.discover.inference import load_model, predict, select_tracks, tracks_by_frame

    video = ctx.video
    n_agents = ctx.project.agents
    cfg: HeatmapsConfig = ctx.config
    dtype = autocast_dtype(cfg.precision, ctx.device)
    model, model_config = load_model(ctx.upstream_path("discover", "model"), ctx.device)
    model = prepare_model(model, ctx.device, cfg)
    info = probe(video.source, video.fps)
    tracks = None
    if model_config.get("input") == "crop" and model_config.get("align") == "heading":
        # The heading's sign comes from the motion over the whole track, not one label map.
        tracks = tracks_by_frame(ctx.read_table("segment", "tracks"), n_agents)
    batches = prefetched(
        with_reductions(
            paired_batches(video.source, ctx.upstream_path("segment", "masks"), cfg.batch_size),
            model_config,
        ),
        cfg.prefetch,
    )
    n_batches = -(-info.n_frames // cfg.batch_size) if info.n_frames > 0 else None
    t0 = time.perf_counter()
    n_frames = 0
    absent = 0
    too_small = 0
    wait = 0.0
    with (
        closing(batches),  # an error here stops the decode thread at once
        ctx.table_writer("") as writer,
        torch.inference_mode(),
        torch.autocast(device_type="cuda", dtype=dtype, enabled=dtype is not None),
    ):
        it = iter(progress(batches, desc=f"heatmaps {video.id}", total=n_batches))
        while True:
            t_wait = time.perf_counter()
            batch = next(it, None)
            wait += time.perf_counter() - t_wait
            if batch is None:
                break
            frames, images, labels, reduced = batch
            pred = predict(
                model,
                model_config,
                images,
                labels,
                n_agents,
                tracks=select_tracks(tracks, frames),
                reduced=reduced,
            )
            present = np.asarray(pred["present"], dtype=bool)
            agents = np.asarray(pred["agents"])
            in_mask = None
            if np.all(agents > 0):
                # Only an absent agent's flag depends on whether its label map has pixels, so
                # only those are looked up (a whole-frame comparison per agent and frame costs
                # more than a crop on large frames).
                in_mask = np.zeros_like(present)
                for i, n in zip(*np.nonzero(~present), strict=True):
                    in_mask[i, n] = (labels[i] == agents[n]).any()
                too_small += int(in_mask.sum())
            writer.write(rows_table(video.id, frames, pred, in_mask))
            n_frames += len(frames)
            absent += int((~present).sum())
    seconds = time.perf_counter() - t0
    ctx.info.update(
        {
            "frames": n_frames,
            "device": ctx.device,
            "seconds": round(seconds, 3),
            "frames_per_second": round(n_frames / seconds, 2) if seconds > 0 else None,
            "input_wait_seconds": round(wait, 3),
            "prefetch": cfg.prefetch,
            "precision": str(dtype).replace("torch.", "") if dtype else "fp32",
            "channels_last": ctx.device == "cuda" and cfg.channels_last,
            "compiled": cfg.compile,
            "absent_agent_frames": absent,
            "mask_too_small_agent_frames": too_small,
        }
    )
    if too_small:
        log.warning(
            "%s: %d agent-frames have a mask too small to survive the resize to %s px; "
            "they are flagged absent (raise stages.discover.image_size to keep them)",
            video.id,
            too_small,
            model_config.get("image_size"),
        )
    log.info(
        "%s: %d frames in %.1f s (%.1f frames/s on %s, %s; %.1f s waiting for decoded input); "
        "%d agent-frames without a mask",
        video.id,
        n_frames,
        seconds,
        n_frames / max(seconds, 1e-9),
        ctx.device,
        ctx.info["precision"],
        wait,
        absent,
    )
