"""Frame-by-frame segmentation (``tracking: false``): the ablation of the tracked masks.

B-KinD-multi's paper compares its tracked masks with masks from a per-frame segmenter (its
SAM-Track row). This module is that ablation for ``method: background``: every frame is
segmented on its own with the same background model as the tracker, and the agent slots of a
frame are given by a rule of that frame alone, so nothing links an animal from one frame to
the next:

1. the frame's foreground blobs (:meth:`stages.segment.background.BackgroundModel.detect`);
2. blobs smaller than 0.4 of the typical animal area are dropped (the tracker joins such
   fragments to the agent it predicts there; without a prediction there is nothing to join
   them to);
3. while there are fewer blobs than agents, the largest blob that holds at least two animals'
   worth of area is split by k-means on its pixel coordinates (:func:`split_kmeans`, the
   tracker's own fallback when it has no seeds);
4. the ``agents`` largest parts of at least that size are kept, and they take slots 1..N in
   raster order of their centroids (top to bottom, then left to right), as a detector lists its objects.

There is no tracking state, no relinking after contacts and no heading vote: ``heading`` is
the orientation of the body axis (the core's ellipse with ``heading_axis: core``, else the
mask's), in (-pi/2, pi/2], with no head/tail sign, and ``score`` is 1. Identities swap
whenever two animals change their raster order, which is what the ablation measures
(IDF1 of :func:`evaluation.identity.mask_metrics`). The outputs follow the same contract as
the tracked masks, so every later stage runs on them unchanged.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from pipeline.masks import MASKS_SCHEMA, SparseLabelPng, encode_label_map
from pipeline.progress import progress
from pipeline.video import iter_frames, prefetch, probe
from stages.segment import MERGED, UNCERTAIN, SegmentConfig
from stages.segment.background import Blob, SegmentError
from stages.segment.detection import check_agent_count, fit_model, no_animal_error, segment_shape
from stages.segment.measure import ABSENT_SHAPE, TrackRows
from stages.segment.quality import untracked_area
from stages.segment.tracking.blobs import Segment, split_kmeans

log = logging.getLogger(__name__)

BATCH = 256  # frames per Parquet row group of the masks file
MIN_PART = 0.4  # parts below this fraction of the animal area are fragments, dropped


def frame_segments(blobs: list[Blob], n_agents: int, animal_area: float) -> list[Segment]:
    """The agents of one frame, in slot order, from its blobs alone (module docstring).

    Parameters
    ----------
    blobs
        The frame's foreground blobs.
    n_agents
        The most agents a frame can hold.
    animal_area
        Typical area of one animal in pixels (the background model's).

    Returns
    -------
    Up to ``n_agents`` segments; the first takes slot 1.
    """
    segments = [
        Segment(b.x0, b.y0, b.mask, j)
        for j, b in enumerate(blobs)
        if b.area >= MIN_PART * animal_area  # a speck must not count as an agent
    ]
    while len(segments) < n_agents:
        # Split the largest blob that holds several animals (once: its parts are not re-split).
        whole = [s for s in segments if not s.merged and round(s.area / animal_area) >= 2]
        if not whole:
            break
        seg = max(whole, key=lambda s: s.area)
        k = min(int(round(seg.area / animal_area)), n_agents - len(segments) + 1)
        parts = split_kmeans(Blob(seg.x0, seg.y0, seg.mask), seg.blob, k)
        segments.remove(seg)
        segments.extend(parts)
    kept = [s for s in segments if s.area >= MIN_PART * animal_area]
    kept = sorted(kept, key=lambda s: -s.area)[:n_agents]
    return sorted(kept, key=lambda s: (s.cy, s.cx))


def segment_video_framewise(
    path: Path,
    video_id: str,
    n_agents: int,
    config: SegmentConfig,
    masks_writer,
    roi_mask: Path | None = None,
    fps: float | None = None,
) -> dict:
    """Segment every frame of a video on its own (``method: background``, ``tracking: false``).

    Parameters
    ----------
    path
        Video file or frame folder, or a frame range of one (:class:`pipeline.video.Clip`).
    video_id
        Id written into every row.
    n_agents
        The most agents in a frame (slots 1..N).
    config
        The stage's settings (those of the background model, ``heading_axis`` and
        ``frame_count_check`` apply; the tracker's do not).
    masks_writer
        Makes the :class:`pipeline.store.TableWriter` of the masks artifact.
    roi_mask
        Resolved ``roi_mask`` image path.
    fps
        The project's frame rate for the video (``None``: the container's).

    Returns
    -------
    A dict of run facts for the manifest, plus ``"tracks"``: the tracks table.
    """
    t_start = time.perf_counter()
    video_info = probe(path, fps)
    length = video_info.n_frames
    model = fit_model(path, length, n_agents, config, roi_mask)
    t_fit = time.perf_counter()
    png = SparseLabelPng(model.height, model.width) if n_agents < 256 else None
    rows = TrackRows(video_id)
    axes: list[float] = []  # the heading column: each row's axis angle, no sign resolved
    detected: list[int] = []
    untracked: list[int] = []  # per frame: foreground where no agent is (quality summary)
    pending: list[tuple[int, bytes]] = []

    def flush(writer) -> None:
        if not pending:
            return
        frames, pngs = zip(*pending, strict=True)
        n = len(frames)
        writer.write(
            pa.table(
                {
                    "video_id": pa.array([video_id] * n, pa.string()),
                    "frame": pa.array(frames, pa.int32()),
                    "height": pa.array([model.height] * n, pa.int32()),
                    "width": pa.array([model.width] * n, pa.int32()),
                    "labels_png": pa.array(pngs, pa.binary()),
                },
                schema=MASKS_SCHEMA,
            )
        )
        pending.clear()

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as in the tracked pass: the decoder's threads use the other cores
    n_frames = 0
    try:
        with masks_writer() as writer:
            frames = iter_frames(path, gray=True, on_mismatch=config.frame_count_check)
            for i, gray in progress(prefetch(frames), desc=f"segment {video_id}", total=length):
                if i != n_frames:
                    raise SegmentError(f"{path}: frame {i} arrived after frame {n_frames - 1}")
                n_frames += 1
                blobs, fore = model.detect(gray)
                detected.append(len(blobs))
                segs = frame_segments(blobs, n_agents, model.animal_area)
                placed = []
                for slot in range(1, n_agents + 1):
                    if slot > len(segs):
                        rows.add(i, slot, ABSENT_SHAPE, 0.0, 0)
                        axes.append(math.nan)
                        continue
                    seg = segs[slot - 1]
                    placed.append((slot, seg.x0, seg.y0, seg.mask))
                    shape, axis = segment_shape(seg, fore, config.heading_axis)
                    flags = (MERGED if seg.merged else 0) | (UNCERTAIN if seg.uncertain else 0)
                    rows.add(i, slot, shape, 1.0, flags, axis)
                    axes.append((axis or shape).angle)
                untracked.append(untracked_area(blobs, placed))
                if png is not None:
                    pending.append((i, png.encode(placed)))
                else:
                    labels = np.zeros((model.height, model.width), np.uint16)
                    for slot, x0, y0, mask in placed:
                        labels[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]][mask] = slot
                    pending.append((i, encode_label_map(labels)))
                if len(pending) >= BATCH:
                    flush(writer)
            if n_frames == 0:
                raise SegmentError(f"{path}: the video has no frames")
            if all(math.isnan(a) for a in axes):  # before the masks are committed
                raise no_animal_error(path, n_frames, model)
            flush(writer)
    finally:
        cv2.setNumThreads(cv_threads)
    check_agent_count(detected, n_agents, config.agents_mode, path)
    table = rows.table()
    heading = table.schema.get_field_index("heading")
    tracks = table.set_column(heading, table.schema.field(heading), pa.array(axes, pa.float32()))
    flags = tracks.column("flags").to_numpy()
    return {
        "tracks": tracks,
        "untracked": np.array(untracked),
        "fps": video_info.fps,
        "frames": n_frames,
        "method": "background",
        "tracking": False,
        "background": config.background,
        "polarity": model.polarity,
        "threshold": round(model.threshold, 2),
        "animal_area": round(model.animal_area, 1),
        "absent_rows": int((flags & 1).sum()),
        "merged_rows": int((flags & 2 > 0).sum()),
        "uncertain_rows": int((flags & 8 > 0).sum()),
        "timing": {
            "background_s": round(t_fit - t_start, 3),
            "segment_s": round(time.perf_counter() - t_fit, 3),
        },
    }
