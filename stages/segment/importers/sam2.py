"""Importer ``sam2``: SAM 2 video-predictor output.

A folder of palette PNGs (pixel value = object id), or a folder with one sub-folder of
binary PNGs per object (sub-folder name = object id), as written by SAM 2's
``vos_inference.py`` with and without ``--per_obj_png_file``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from stages.segment.importers.base import (
    LAST_NUMBER,
    FrameMasks,
    MaskImportError,
    Source,
    combine_objects,
    numbered_files,
    read_id_image,
)
from stages.segment.importers.label_png import IdImageFolder


class PerObjectFolders(Source):
    """SAM 2 ``--per_obj_png_file`` layout: ``<folder>/<object id>/<frame>.png`` binary masks."""

    def __init__(self, folder: Path, *args):
        super().__init__(folder, *args)
        self.objects: list[tuple[int, list[Path]]] = []
        for k, sub in enumerate(sorted(p for p in folder.iterdir() if p.is_dir())):
            m = LAST_NUMBER.search(sub.name)
            oid = int(m.group(1)) + 1 if m else k + 1  # +1: object 0 must not be background
            self.objects.append((oid, numbered_files(sub, self.first_index, self.n)))

    def frames(self) -> Iterator[FrameMasks]:
        for f in range(self.n):
            objs = []
            for oid, files in self.objects:
                m = read_id_image(files[f], allow_rgb=True) > 0
                self._check_size(m, files[f], f)
                objs.append((oid, m, 1.0))
            fm = combine_objects(self.h, self.w, objs)
            fm.frame = f
            yield fm


def open_source(folder: Path, n: int, h: int, w: int, config) -> Source:
    """Per-object sub-folders when ``folder`` has any with PNGs, else palette PNGs."""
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
