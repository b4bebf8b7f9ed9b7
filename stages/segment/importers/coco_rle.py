"""Importer ``coco-rle``: COCO-style RLE or polygon masks in one JSON file, or a MOTS file.

A list of annotations, or a dict with ``annotations`` (and optionally ``images`` giving each
``image_id`` a ``frame_id``); each annotation names its frame (``frame``, ``frame_id`` or
``image_id``) and its object (``track_id``, ``instance_id``, ``object_id`` or ``obj_id``).
YouTube-VIS results (one entry per object with a per-frame ``segmentations`` list) and MOTS
``.txt`` files (``frame id class height width rle``) are read too.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from stages.segment.importers.base import (
    LAST_NUMBER,
    FrameMasks,
    MaskImportError,
    Source,
    combine_objects,
    describe_frames,
)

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
                f"{path}: masks for frames {describe_frames(extra)} outside the video's "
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
                elif "file_name" in im and LAST_NUMBER.search(Path(im["file_name"]).stem):
                    images[im["id"]] = int(LAST_NUMBER.search(Path(im["file_name"]).stem).group(1))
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
            fm = combine_objects(self.h, self.w, objs)
            fm.frame = f
            yield fm


def open_source(path: Path, n: int, h: int, w: int, config) -> Source:
    """The masks of the RLE / polygon JSON or MOTS text file ``path``."""
    return RleFile(path, n, h, w, config)
