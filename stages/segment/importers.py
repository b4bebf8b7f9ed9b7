"""Importers: masks made by other tools, mapped onto stable agent slots 1..N.

Sources (``method``):

``deva``
    A DEVA output folder: ``Annotations/*.png`` (or ``Annotations/<name>/*.png``), one per
    frame. 24-bit RGB images decode as ``id = R + 256 G + 65536 B`` (DEVA's long ids); L and
    P mode images as the pixel value. An optional ``pred.json`` (``annotations`` entries with
    ``file_name`` and ``segments_info``: ``id``, ``category_id``, ``score``) gives scores and
    categories.
``sam2``
    SAM 2 video-predictor output: a folder of palette PNGs (pixel value = object id), or a
    folder with one sub-folder of binary PNGs per object (sub-folder name = object id), as
    written by SAM 2's ``vos_inference.py`` with and without ``--per_obj_png_file``.
``coco-rle``
    A JSON file of COCO-style RLE (or polygon) segmentations: a list of annotations, or a
    dict with ``annotations`` (and optionally ``images`` giving each ``image_id`` a
    ``frame_id``); each annotation names its frame (``frame``, ``frame_id`` or ``image_id``)
    and its object (``track_id``, ``instance_id``, ``object_id`` or ``obj_id``). YouTube-VIS
    results (one entry per object with a per-frame ``segmentations`` list) and MOTS ``.txt``
    files (``frame id class height width rle``) are read too.
``label-png``
    A folder of single-channel label-map PNGs (8 or 16 bit, or palette): pixel value = id.

Frame numbers come from the last integer in each file name (minus ``first_index``); a folder
whose numbers leave gaps is an error naming the missing frames.

Ids are mapped to slots in two steps, both global over the whole video: tracklets (one per
source id) are linked end-to-start by one min-cost assignment on mask overlap and distance
(:func:`link_tracklets`), so an object whose id dies and is re-born under a new id rejoins its
chain; then the N chains with the largest coverage become slots 1..N (ordered by first
appearance) and any further chain joins the slot it does not overlap in time and ends
closest to, or is dropped. Where imported masks overlap, the pixel goes to the object with
the higher score (the lower id on ties) and both are flagged ``OVERLAP``. Scores are the
source's (DEVA, COCO) or 1.0 when it has none.
"""

from __future__ import annotations

import json
import logging
import math
import re
import warnings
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
from stages.segment.measure import TrackRows, contrast_core, core_shape, measure_label_map

log = logging.getLogger(__name__)

_NUMBER = re.compile(r"(\d+)(?!.*\d)")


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


def _describe_frames(frames: list[int], limit: int = 12) -> str:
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
        m = _NUMBER.search(p.stem)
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
            f"{folder}: mask files for frames {_describe_frames(extra)} outside the video's "
            f"{n_frames} frames (first_index {first_index}; file {by_frame[extra[0]].name})"
        )
    missing = [f for f in range(n_frames) if f not in by_frame]
    if missing:
        raise MaskImportError(
            f"{folder}: no mask file for {len(missing)} of {n_frames} frames: "
            f"{_describe_frames(missing)} (first_index {first_index})"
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


def _combine(h: int, w: int, objects: list[tuple[int, np.ndarray, float]]) -> FrameMasks:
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


class IdImageFolder(Source):
    """One id-map PNG per frame (DEVA Annotations, SAM 2 palette PNGs, label-map PNGs)."""

    def __init__(self, folder: Path, *args, allow_rgb: bool = True, meta: dict | None = None):
        super().__init__(folder, *args)
        self.files = numbered_files(folder, self.first_index, self.n)
        self.allow_rgb = allow_rgb
        self.meta = meta or {}  # file stem -> {id: (category, score)}

    def frames(self) -> Iterator[FrameMasks]:
        for f, p in enumerate(self.files):
            ids = read_id_image(p, self.allow_rgb)
            self._check_size(ids, p, f)
            info = self.meta.get(p.stem, {})
            scores = {}
            if info:
                drop = [
                    i
                    for i, (cat, _) in info.items()
                    if self.categories and cat not in self.categories
                ]
                if drop:
                    ids[np.isin(ids, drop)] = 0
                scores = {i: s for i, (_, s) in info.items() if i not in drop}
            elif self.categories:
                raise MaskImportError(
                    f"{p}: categories are set but there is no category information for this frame"
                )
            yield FrameMasks(f, ids, scores)


def _deva(folder: Path, n: int, h: int, w: int, config) -> Source:
    ann = folder / "Annotations"
    if not ann.is_dir():
        raise MaskImportError(f"{folder}: not a DEVA output folder (no Annotations/ sub-folder)")
    if not any(p.suffix.lower() == ".png" for p in ann.iterdir()):
        subs = [p for p in ann.iterdir() if p.is_dir()]
        if len(subs) == 1:
            ann = subs[0]
    meta: dict[str, dict[int, tuple[int, float]]] = {}
    pred = folder / "pred.json"
    if pred.is_file():
        try:
            data = json.loads(pred.read_text())
        except json.JSONDecodeError as exc:
            raise MaskImportError(f"{pred}: not valid JSON ({exc})") from exc
        for k, a in enumerate(data.get("annotations", []) if isinstance(data, dict) else []):
            name = a.get("file_name")
            if name is None:
                raise MaskImportError(f"{pred}: annotations[{k}] has no file_name")
            meta[Path(name).stem] = {
                int(s["id"]): (int(s.get("category_id", 0)), float(s.get("score", 1.0)))
                for s in a.get("segments_info", [])
            }
    return IdImageFolder(ann, n, h, w, config, meta=meta)


class PerObjectFolders(Source):
    """SAM 2 ``--per_obj_png_file`` layout: ``<folder>/<object id>/<frame>.png`` binary masks."""

    def __init__(self, folder: Path, *args):
        super().__init__(folder, *args)
        self.objects: list[tuple[int, list[Path]]] = []
        for k, sub in enumerate(sorted(p for p in folder.iterdir() if p.is_dir())):
            m = _NUMBER.search(sub.name)
            oid = int(m.group(1)) + 1 if m else k + 1  # +1: object 0 must not be background
            self.objects.append((oid, numbered_files(sub, self.first_index, self.n)))

    def frames(self) -> Iterator[FrameMasks]:
        for f in range(self.n):
            objs = []
            for oid, files in self.objects:
                m = read_id_image(files[f], allow_rgb=True) > 0
                self._check_size(m, files[f], f)
                objs.append((oid, m, 1.0))
            fm = _combine(self.h, self.w, objs)
            fm.frame = f
            yield fm


def _sam2(folder: Path, n: int, h: int, w: int, config) -> Source:
    if not folder.is_dir():
        raise MaskImportError(f"{folder}: SAM 2 mask folder does not exist")
    subs = [
        p
        for p in folder.iterdir()
        if p.is_dir() and any(q.suffix.lower() == ".png" for q in p.iterdir())
    ]
    if subs:
        return PerObjectFolders(folder, n, h, w, config)
    return IdImageFolder(folder, n, h, w, config, allow_rgb=False)


_OBJECT_KEYS = ("track_id", "instance_id", "object_id", "obj_id")
_FRAME_KEYS = ("frame", "frame_id", "frame_index", "image_id")


class RleFile(Source):
    """COCO-style RLE / polygon JSON, YouTube-VIS results, or a MOTS text file."""

    def __init__(self, path: Path, *args):
        super().__init__(path, *args)
        if not path.is_file():
            raise MaskImportError(f"{path}: mask file does not exist")
        self.by_frame: dict[int, list[tuple[int, object, float]]] = {}
        if path.suffix.lower() == ".txt":
            self._read_mots()
        else:
            self._read_json()
        extra = sorted(f for f in self.by_frame if f < 0 or f >= self.n)
        if extra:
            raise MaskImportError(
                f"{path}: masks for frames {_describe_frames(extra)} outside the video's "
                f"{self.n} frames (first_index {self.first_index})"
            )

    def _add(self, frame: int, oid: int, seg, score: float, category) -> None:
        if self.categories and category not in self.categories:
            return
        self.by_frame.setdefault(frame, []).append((oid, seg, score))

    def _read_mots(self) -> None:
        for k, line in enumerate(self.path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != 6:
                raise MaskImportError(
                    f"{self.path}:{k}: expected 'frame id class height width rle'"
                )
            frame, oid, cls, h, w = (int(x) for x in parts[:5])
            if cls == 10:  # MOTS ignore regions
                continue
            seg = {"size": [h, w], "counts": parts[5]}
            self._add(frame - self.first_index, oid, seg, 1.0, cls)

    def _read_json(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except json.JSONDecodeError as exc:
            raise MaskImportError(f"{self.path}: not valid JSON ({exc})") from exc
        images: dict = {}
        if isinstance(data, dict):
            for im in data.get("images", []) or []:
                if "frame_id" in im or "frame_index" in im:
                    images[im["id"]] = int(im.get("frame_id", im.get("frame_index")))
                elif "file_name" in im and _NUMBER.search(Path(im["file_name"]).stem):
                    images[im["id"]] = int(_NUMBER.search(Path(im["file_name"]).stem).group(1))
            anns = data.get("annotations")
            if anns is None:
                raise MaskImportError(f"{self.path}: JSON object without 'annotations'")
        else:
            anns = data
        if not isinstance(anns, list):
            raise MaskImportError(f"{self.path}: expected a list of annotations")
        for k, a in enumerate(anns):
            where = f"{self.path}: annotations[{k}]"
            if not isinstance(a, dict):
                raise MaskImportError(f"{where}: expected an object")
            score = float(a.get("score", 1.0))
            cat = a.get("category_id")
            if "segmentations" in a:  # YouTube-VIS: one entry per object
                oid = int(a.get("id", a.get("instance_id", k))) + 1  # id 0 is not background
                for f, seg in enumerate(a["segmentations"]):
                    if seg:
                        self._add(f, oid, seg, score, cat)
                continue
            key = next((x for x in _OBJECT_KEYS if x in a), None)
            if key is None:
                raise MaskImportError(f"{where}: no object id (one of {', '.join(_OBJECT_KEYS)})")
            fkey = next((x for x in _FRAME_KEYS if x in a), None)
            if fkey is None:
                raise MaskImportError(f"{where}: no frame (one of {', '.join(_FRAME_KEYS)})")
            frame = a[fkey]
            if fkey == "image_id" and images:
                if frame not in images:
                    raise MaskImportError(f"{where}: image_id {frame} not in 'images'")
                frame = images[frame]
            if "segmentation" not in a:
                raise MaskImportError(f"{where}: no 'segmentation'")
            self._add(int(frame) - self.first_index, int(a[key]) + 1, a["segmentation"], score, cat)

    def _decode(self, seg, frame: int) -> np.ndarray:
        from pycocotools import mask as mask_utils

        try:
            if isinstance(seg, list):  # polygons
                rles = mask_utils.frPyObjects(seg, self.h, self.w)
                rle = mask_utils.merge(rles)
            else:
                h, w = seg["size"]
                if (h, w) != (self.h, self.w):
                    raise MaskImportError(
                        f"{self.path}: mask of frame {frame} is {w}x{h}, the video's frames are "
                        f"{self.w}x{self.h}"
                    )
                counts = seg["counts"]
                rle = (
                    mask_utils.frPyObjects(seg, h, w)
                    if isinstance(counts, list)
                    else {
                        "size": [h, w],
                        "counts": counts.encode() if isinstance(counts, str) else counts,
                    }
                )
            with warnings.catch_warnings():
                # pycocotools' numpy-2 copy-keyword notice, on every decode
                warnings.simplefilter("ignore", DeprecationWarning)
                return mask_utils.decode(rle).astype(bool)
        except (KeyError, TypeError, ValueError) as exc:
            raise MaskImportError(f"{self.path}: bad segmentation in frame {frame}: {exc}") from exc

    def frames(self) -> Iterator[FrameMasks]:
        for f in range(self.n):
            objs = [
                (oid, self._decode(seg, f), score) for oid, seg, score in self.by_frame.get(f, [])
            ]
            for _, m, _ in objs:
                self._check_size(m, self.path, f)
            fm = _combine(self.h, self.w, objs)
            fm.frame = f
            yield fm


def open_source(method: str, path: Path, n: int, h: int, w: int, config) -> Source:
    """The :class:`Source` for ``method`` reading ``path``."""
    if method == "deva":
        return _deva(path, n, h, w, config)
    if method == "sam2":
        return _sam2(path, n, h, w, config)
    if method == "coco-rle":
        return RleFile(path, n, h, w, config)
    if method == "label-png":
        return IdImageFolder(path, n, h, w, config, allow_rgb=False)
    raise ValueError(f"unknown import method {method!r}")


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
        ``deva``, ``sam2``, ``coco-rle`` or ``label-png``.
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
