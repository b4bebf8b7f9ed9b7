"""What every mask importer shares: reading the masks, and mapping their ids onto agent slots.

An importer (one module of :mod:`stages.segment.importers` per format) gives a
:class:`Source`, which yields a video's imported masks frame by frame as id maps
(:class:`FrameMasks`). Folder formats find their files with :func:`numbered_files` and read
them with :func:`read_id_image`; formats with one mask per object paint them into one id map
with :func:`combine_objects`.

Frame numbers come from the last integer in each file name (minus ``first_index``); a folder
whose numbers leave gaps is an error naming the missing frames.

:func:`import_masks` then maps ids to slots in two steps, both global over the whole video:
tracklets (one per source id) are linked end-to-start by one min-cost assignment on mask
overlap and distance (:func:`link_tracklets`), so an object whose id dies and is re-born
under a new id rejoins its chain; then the N chains with the largest coverage become slots
1..N (ordered by first appearance) and any further chain joins the slot it does not overlap
in time and ends closest to, or is dropped (:func:`assign_slots`). Where imported masks
overlap, the pixel goes to the object with the higher score (the lower id on ties) and both
are flagged ``OVERLAP``. Scores are the source's (DEVA, COCO) or 1.0 when it has none.
"""

from __future__ import annotations

import importlib
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from pipeline.masks import encode_label_map
from pipeline.progress import progress
from pipeline.video import iter_frames, probe
from stages.segment import OVERLAP
from stages.segment.background import SegmentError
from stages.segment.heading import heading_lag
from stages.segment.importers import IMPORTERS
from stages.segment.measure import TrackRows, contrast_core, core_shape, measure_label_map

# The package's name, which the importers' log lines have always carried (the CLI prints it).
log = logging.getLogger(__package__)

LAST_NUMBER = re.compile(r"(\d+)(?!.*\d)")
"""The last integer in a name: a mask file's frame number, or an object folder's id."""


class MaskImportError(SegmentError):
    """Imported masks are missing, malformed or do not fit the video."""


# ---------------------------------------------------------------------- reading images


def read_id_image(path: Path, allow_rgb: bool = True) -> np.ndarray:
    """An id map (int64, 0 = background) from a PNG: RGB as R + 256 G + 65536 B, else values."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            mode = im.mode
            arr = np.array(im)
    except (OSError, ValueError) as exc:
        raise MaskImportError(f"{path}: cannot read mask image ({exc})") from exc
    if arr.ndim == 3:
        if not allow_rgb:
            raise MaskImportError(
                f"{path}: colour ({mode}) image, expected a single-channel label map "
                "(use method: deva for 24-bit RGB ids)"
            )
        rgb = arr[..., :3].astype(np.int64)
        return rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2]
    return arr.astype(np.int64)


def describe_frames(frames: list[int], limit: int = 12) -> str:
    """``0-3, 7, 9-12`` style list of frame numbers (shortened after ``limit`` ranges)."""
    ranges: list[str] = []
    start = prev = None
    for f in sorted(frames):
        if start is None:
            start = prev = f
        elif f == prev + 1:
            prev = f
        else:
            ranges.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = f
    if start is not None:
        ranges.append(f"{start}" if start == prev else f"{start}-{prev}")
    more = f", ... ({len(ranges) - limit} more ranges)" if len(ranges) > limit else ""
    return ", ".join(ranges[:limit]) + more


def numbered_files(folder: Path, first_index: int, n_frames: int) -> list[Path]:
    """PNG files of ``folder`` in frame order, checked to cover frames 0..n_frames-1 exactly.

    Raises
    ------
    MaskImportError
        Naming the missing frames, duplicate numbers, or files beyond the video's end.
    """
    if not folder.is_dir():
        raise MaskImportError(f"{folder}: mask folder does not exist")
    by_frame: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() != ".png" or not p.is_file():
            continue
        m = LAST_NUMBER.search(p.stem)
        if m is None:
            raise MaskImportError(f"{p}: file name has no frame number")
        f = int(m.group(1)) - first_index
        if f in by_frame:
            raise MaskImportError(f"{p}: frame {f} also in {by_frame[f].name}")
        by_frame[f] = p
    if not by_frame:
        raise MaskImportError(f"{folder}: no PNG mask files")
    extra = sorted(f for f in by_frame if f < 0 or f >= n_frames)
    if extra:
        raise MaskImportError(
            f"{folder}: mask files for frames {describe_frames(extra)} outside the video's "
            f"{n_frames} frames (first_index {first_index}; file {by_frame[extra[0]].name})"
        )
    missing = [f for f in range(n_frames) if f not in by_frame]
    if missing:
        raise MaskImportError(
            f"{folder}: no mask file for {len(missing)} of {n_frames} frames: "
            f"{describe_frames(missing)} (first_index {first_index})"
        )
    return [by_frame[f] for f in range(n_frames)]


# ---------------------------------------------------------------------- sources


@dataclass
class FrameMasks:
    """One frame of imported masks: an id map plus per-id scores and overlap flags."""

    frame: int
    ids: np.ndarray
    scores: dict[int, float] = field(default_factory=dict)
    overlapped: set[int] = field(default_factory=set)


class Source:
    """Iterates a video's imported masks frame by frame (re-iterable: two passes are made)."""

    def __init__(self, path: Path, n_frames: int, height: int, width: int, config):
        self.path = path
        self.n = n_frames
        self.h = height
        self.w = width
        self.first_index = config.first_index
        self.categories = set(config.categories)

    def frames(self) -> Iterator[FrameMasks]:
        raise NotImplementedError

    def _check_size(self, arr: np.ndarray, where: Path | str, frame: int) -> None:
        if arr.shape[:2] != (self.h, self.w):
            raise MaskImportError(
                f"{where}: mask of frame {frame} is {arr.shape[1]}x{arr.shape[0]}, the video's "
                f"frames are {self.w}x{self.h}"
            )


def combine_objects(h: int, w: int, objects: list[tuple[int, np.ndarray, float]]) -> FrameMasks:
    """Paint per-object boolean masks into one id map; higher score (then lower id) wins."""
    ids = np.zeros((h, w), np.int64)
    scores: dict[int, float] = {}
    overlapped: set[int] = set()
    order = sorted(objects, key=lambda o: (-o[2], o[0]))
    for oid, mask, score in order:
        taken = mask & (ids > 0)
        if taken.any():
            overlapped.add(oid)
            overlapped.update(int(v) for v in np.unique(ids[taken]))
        ids[mask & (ids == 0)] = oid
        scores[oid] = score
    return FrameMasks(-1, ids, scores, overlapped)


def open_source(method: str, path: Path, n: int, h: int, w: int, config) -> Source:
    """The :class:`Source` for ``method`` reading ``path`` (the module :data:`IMPORTERS` names)."""
    if method not in IMPORTERS:
        raise ValueError(f"unknown import method {method!r}")
    return importlib.import_module(IMPORTERS[method].module).open_source(path, n, h, w, config)


# ---------------------------------------------------------------------- tracklets and slots


@dataclass
class Tracklet:
    """Everything the linker needs to know about one source id."""

    oid: int
    first: int
    last: int
    frames: int = 0
    area: int = 0
    first_box: tuple = ()
    first_mask: np.ndarray | None = None
    last_box: tuple = ()
    last_mask: np.ndarray | None = None
    cxy_first: tuple[float, float] = (0.0, 0.0)
    cxy_last: tuple[float, float] = (0.0, 0.0)


def _objects(ids: np.ndarray) -> dict[int, tuple[tuple[int, int, int, int], np.ndarray]]:
    """Per id in an id map: bounding box ``(x0, y0, x1, y1)`` and boolean crop."""
    flat = np.flatnonzero(ids)
    if len(flat) == 0:
        return {}
    w = ids.shape[1]
    vals = ids.ravel()[flat]
    order = np.argsort(vals, kind="stable")
    vals, flat = vals[order], flat[order]
    uniq, starts = np.unique(vals, return_index=True)
    out = {}
    for k, oid in enumerate(uniq):
        sl = flat[starts[k] : starts[k + 1] if k + 1 < len(uniq) else len(flat)]
        ys, xs = sl // w, sl % w
        x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
        crop = np.zeros((y1 - y0, x1 - x0), bool)
        crop[ys - y0, xs - x0] = True
        out[int(oid)] = ((x0, y0, x1, y1), crop)
    return out


def _box_iou(a_box, a_mask, b_box, b_mask) -> float:
    x0, y0 = max(a_box[0], b_box[0]), max(a_box[1], b_box[1])
    x1, y1 = min(a_box[2], b_box[2]), min(a_box[3], b_box[3])
    inter = 0
    if x1 > x0 and y1 > y0:
        a = a_mask[y0 - a_box[1] : y1 - a_box[1], x0 - a_box[0] : x1 - a_box[0]]
        b = b_mask[y0 - b_box[1] : y1 - b_box[1], x0 - b_box[0] : x1 - b_box[0]]
        inter = int(np.count_nonzero(a & b))
    union = int(a_mask.sum()) + int(b_mask.sum()) - inter
    return inter / union if union else 0.0


def link_tracklets(tracklets: list[Tracklet], no_link: float = 1.5) -> list[list[Tracklet]]:
    """Chain tracklets by one global min-cost assignment of ends to starts.

    A link ``i -> j`` is possible when ``i`` ends before ``j`` starts; its cost is
    ``1 - IoU`` of ``i``'s last and ``j``'s first mask, plus their centroid distance in
    object lengths and a small penalty per frame of gap. Leaving an end (or a start)
    unlinked costs ``no_link``; links dearer than that are never made.
    """
    n = len(tracklets)
    if n == 0:
        return []
    big = 1e9
    cost = np.full((n, n), big)
    for i, a in enumerate(tracklets):
        length = math.sqrt(max(a.area / max(a.frames, 1), 1.0))
        for j, b in enumerate(tracklets):
            if i == j or b.first <= a.last:
                continue
            gap = b.first - a.last
            iou = _box_iou(a.last_box, a.last_mask, b.first_box, b.first_mask)
            dist = (
                math.hypot(b.cxy_first[0] - a.cxy_last[0], b.cxy_first[1] - a.cxy_last[1]) / length
            )
            c = (1 - iou) + dist / max(1.0, math.sqrt(gap)) + 0.001 * gap
            if c < no_link:
                cost[i, j] = c
    # Augmented matrix: [[links, end i unlinked], [start j unlinked, dummy]].
    aug = np.full((2 * n, 2 * n), big)
    aug[:n, :n] = cost
    aug[:n, n:][np.diag_indices(n)] = no_link
    aug[n:, :n][np.diag_indices(n)] = no_link
    # Dummy-to-dummy pairs are free: they only balance the links that were made.
    aug[n:, n:] = 0.0
    rows, cols = linear_sum_assignment(aug)
    nxt = {
        int(r): int(c)
        for r, c in zip(rows, cols, strict=True)
        if r < n and c < n and cost[r, c] < big
    }
    has_prev = set(nxt.values())
    chains = []
    for i in range(n):
        if i in has_prev:
            continue
        chain = [tracklets[i]]
        while i in nxt:
            i = nxt[i]
            chain.append(tracklets[i])
        chains.append(chain)
    return chains


def assign_slots(chains: list[list[Tracklet]], n_agents: int) -> dict[int, int]:
    """Source id -> agent slot (1..n_agents); ids of dropped chains are absent."""

    def coverage(chain):
        return sum(t.area for t in chain)

    ranked = sorted(chains, key=coverage, reverse=True)
    kept = sorted(
        ranked[:n_agents], key=lambda c: (c[0].first, c[0].cxy_first[1], c[0].cxy_first[0])
    )
    slot_of: dict[int, int] = {}
    spans: list[list[tuple[int, int, Tracklet]]] = []
    for s, chain in enumerate(kept, start=1):
        spans.append([(t.first, t.last, t) for t in chain])
        for t in chain:
            slot_of[t.oid] = s
    for chain in ranked[n_agents:]:
        best, best_d = None, math.inf
        for s, sp in enumerate(spans, start=1):
            if any(not (t.last < a or b < t.first) for a, b, _ in sp for t in chain):
                continue
            # Distance from the chain's start to the slot's nearest earlier end (or vice versa).
            d = math.inf
            for a, b, u in sp:
                for t in chain:
                    if b < t.first:
                        d = min(
                            d,
                            math.hypot(
                                t.cxy_first[0] - u.cxy_last[0], t.cxy_first[1] - u.cxy_last[1]
                            ),
                        )
                    if t.last < a:
                        d = min(
                            d,
                            math.hypot(
                                u.cxy_first[0] - t.cxy_last[0], u.cxy_first[1] - t.cxy_last[1]
                            ),
                        )
            if d < best_d:
                best, best_d = s, d
        ids = [t.oid for t in chain]
        if best is None:
            log.warning("imported ids %s overlap in time with all %d slots: dropped", ids, n_agents)
            continue
        spans[best - 1].extend((t.first, t.last, t) for t in chain)
        for t in chain:
            slot_of[t.oid] = best
    return slot_of


# ---------------------------------------------------------------------- the import


def import_masks(
    method: str,
    source: Path,
    video_path: Path,
    video_id: str,
    n_agents: int,
    config,
    masks_writer,
    fps: float | None = None,
) -> dict:
    """Import a video's masks, map ids to stable slots, write masks; return info + tracks.

    Parameters
    ----------
    method
        The importer, a key of :data:`stages.segment.importers.IMPORTERS`.
    source
        The resolved source path.
    video_path
        The video (for the frame count and size the masks must match).
    video_id
        Id written into every row.
    n_agents
        Number of agent slots.
    config
        The stage's :class:`stages.segment.SegmentConfig`.
    masks_writer
        Makes the masks artifact's :class:`pipeline.store.TableWriter`.
    fps
        The project's frame rate for the video (``None``: the container's); sets the time
        window of the motion that resolves the heading.
    """
    info = probe(video_path, fps)
    src = open_source(method, Path(source), info.n_frames, info.height, info.width, config)
    tracklets: dict[int, Tracklet] = {}
    for fm in progress(src.frames(), desc=f"scan {video_id}", total=src.n):
        for oid, (box, crop) in _objects(fm.ids).items():
            area = int(crop.sum())
            ys, xs = np.nonzero(crop)
            c = (float(xs.mean()) + box[0], float(ys.mean()) + box[1])
            t = tracklets.get(oid)
            if t is None:
                t = tracklets[oid] = Tracklet(
                    oid, fm.frame, fm.frame, first_box=box, first_mask=crop, cxy_first=c
                )
            t.last, t.last_box, t.last_mask, t.cxy_last = fm.frame, box, crop, c
            t.frames += 1
            t.area += area
    if not tracklets:
        raise MaskImportError(f"{source}: the imported masks contain no object in any frame")
    chains = link_tracklets(sorted(tracklets.values(), key=lambda t: (t.first, t.oid)))
    slot_of = assign_slots(chains, n_agents)
    known = np.array(sorted(slot_of), np.int64)
    slots = np.array([slot_of[k] for k in known], np.int64)
    rows = TrackRows(video_id, heading_lag(info.fps))
    frames_seen = 0
    video = None
    if config.heading_axis == "core":
        video = iter_frames(video_path, gray=True, on_mismatch=config.frame_count_check)
    with masks_writer() as writer:
        batch_f, batch_png, batch_hw = [], [], []
        for fm in progress(src.frames(), desc=f"import {video_id}", total=src.n):
            pos = np.searchsorted(known, fm.ids)
            pos = np.clip(pos, 0, len(known) - 1)
            hit = (known[pos] == fm.ids) & (fm.ids > 0)
            labels = np.where(hit, slots[pos], 0).astype(np.uint8 if n_agents < 256 else np.uint16)
            shapes = measure_label_map(labels, n_agents)
            axes = (
                {}
                if video is None
                else _core_axes(video, fm.frame, video_path, labels, shapes, config)
            )
            by_slot_score: dict[int, float] = {}
            by_slot_flags: dict[int, int] = {}
            for oid, s in fm.scores.items():
                if oid in slot_of:
                    by_slot_score[slot_of[oid]] = s
            for oid in fm.overlapped:
                if oid in slot_of:
                    by_slot_flags[slot_of[oid]] = OVERLAP
            for slot in range(1, n_agents + 1):
                rows.add(
                    fm.frame,
                    slot,
                    shapes[slot],
                    by_slot_score.get(slot, 1.0),
                    by_slot_flags.get(slot, 0),
                    axes.get(slot),
                )
            batch_f.append(fm.frame)
            batch_png.append(encode_label_map(labels))
            batch_hw.append(labels.shape)
            frames_seen += 1
            if len(batch_f) >= 256:
                writer.write(_table(video_id, batch_f, batch_hw, batch_png))
                batch_f, batch_png, batch_hw = [], [], []
        if batch_f:
            writer.write(_table(video_id, batch_f, batch_hw, batch_png))
    if video is not None:
        video.close()
    tracks = rows.table()
    flags = tracks.column("flags").to_numpy()
    return {
        "tracks": tracks,
        "fps": info.fps,
        "frames": frames_seen,
        "method": method,
        "source": str(source),
        "source_ids": len(tracklets),
        "chains": len(chains),
        "absent_rows": int((flags & 1).sum()),
        "overlap_rows": int((flags & OVERLAP > 0).sum()),
    }


def _core_axes(video, frame: int, video_path: Path, labels: np.ndarray, shapes: dict, config):
    """Body-core shapes per slot for the heading (:func:`stages.segment.measure.contrast_core`).

    ``video`` yields the video's grey frames in step with the imported frames.
    """
    got = next(video, None)
    if got is None or got[0] != frame:
        where = "ended" if got is None else f"gave frame {got[0]}"
        raise MaskImportError(
            f"{video_path}: the video {where} where the imported masks have frame {frame} "
            "(set stages.segment heading_axis: mask to resolve headings on the masks alone)"
        )
    gray = got[1]
    h, w = labels.shape
    out = {}
    for slot, shape in shapes.items():
        if shape.area == 0:
            continue
        x0, y0 = max(shape.x0 - 2, 0), max(shape.y0 - 2, 0)
        x1, y1 = min(shape.x1 + 2, w), min(shape.y1 + 2, h)
        mask = labels[y0:y1, x0:x1] == slot
        core = contrast_core(mask, gray[y0:y1, x0:x1], config.polarity)
        out[slot] = core_shape(mask, core, x0, y0)
    return out


def _table(video_id, frames, hw, pngs):
    import pyarrow as pa

    from pipeline.masks import MASKS_SCHEMA

    return pa.table(
        {
            "video_id": pa.array([video_id] * len(frames), pa.string()),
            "frame": pa.array(frames, pa.int32()),
            "height": pa.array([h for h, _ in hw], pa.int32()),
            "width": pa.array([w for _, w in hw], pa.int32()),
            "labels_png": pa.array(pngs, pa.binary()),
        },
        schema=MASKS_SCHEMA,
    )
