"""The mask importers of the segment stage: one registry of the formats ``method`` can name.

Each importer is one module of this package that reads one tool's masks, and one line of
:data:`IMPORTERS`, which gives its ``method`` name, its module and where its masks are when
``stages.segment.source`` is not set. ``SegmentConfig.method`` and its checks, and the
stage's default sources, are made from :data:`IMPORTERS`.

An importer module defines ``open_source(path, n, h, w, config)``, which returns a
:class:`stages.segment.importers.base.Source` of the masks at ``path`` for a video of ``n``
frames of ``h`` x ``w`` pixels (``config``: the stage's
:class:`~stages.segment.SegmentConfig`). What all importers share (finding a method's
``open_source``, reading numbered PNGs, linking ids into agent slots, writing masks and
tracks) is :mod:`stages.segment.importers.base`.

This module is read when the stage is declared, so it imports no importer (nor numpy): a
method's module is imported when a video is imported with it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Importer:
    """One mask format.

    Attributes
    ----------
    module
        The module that reads it (defines ``open_source``).
    default_source
        Where a video's masks are when ``source`` is not set: a path template with
        ``{video}``, relative to the project file's folder.
    """

    module: str
    default_source: str


IMPORTERS: dict[str, Importer] = {
    "deva": Importer("stages.segment.importers.deva", "deva/{video}"),
    "sam2": Importer("stages.segment.importers.sam2", "sam2/{video}"),
    "coco-rle": Importer("stages.segment.importers.coco_rle", "masks/{video}.json"),
    "label-png": Importer("stages.segment.importers.label_png", "labels/{video}"),
}
"""The importers by ``method`` name, in the order the documentation and errors list them."""
