"""Importer ``label-png``: a folder of label-map PNGs, one per frame, pixel value = object id.

The PNGs are single-channel (8 or 16 bit, or palette). :class:`IdImageFolder` reads any
folder of one id-map PNG per frame; the DEVA and SAM 2 importers use it too.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from stages.segment.importers.base import (
    FrameMasks,
    MaskImportError,
    Source,
    numbered_files,
    read_id_image,
)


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


def open_source(folder: Path, n: int, h: int, w: int, config) -> Source:
    """The label maps of ``folder`` (colour images are an error)."""
    return IdImageFolder(folder, n, h, w, config, allow_rgb=False)
