"""Importer ``deva``: a DEVA output folder.

``Annotations/*.png`` (or ``Annotations/<name>/*.png``), one per frame. 24-bit RGB images
decode as ``id = R + 256 G + 65536 B`` (DEVA's long ids); L and P mode images as the pixel
value. An optional ``pred.json`` (``annotations`` entries with ``file_name`` and
``segments_info``: ``id``, ``category_id``, ``score``) gives scores and categories.
"""

from __future__ import annotations

import json
from pathlib import Path

from stages.segment.importers.base import MaskImportError, Source
from stages.segment.importers.label_png import IdImageFolder


def open_source(folder: Path, n: int, h: int, w: int, config) -> Source:
    """The id maps of a DEVA output ``folder``, with ``pred.json``'s scores and categories."""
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
