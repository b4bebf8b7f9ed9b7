"""The one writer of project files (``project.yaml``): its document, its paths, its bytes.

Whatever writes a project file (``bkind import``, ``bkind synth``, ``bkind demo``, the
benchmarks) builds or edits the document as a dict and hands it to
:func:`write_project_file`, so every project file has the same layout: optional ``# ``
comment lines, then the keys in the order given (``workdir``, ``agents``, ``device``,
``videos``, ``stages`` for a new document from :func:`project_document`), block style,
written atomically. :func:`video_entry` builds one entry of ``videos`` with its paths
relative to the file's folder where they lie inside it (:func:`relative_path`), so that a
project folder can be moved as a whole. :func:`pipeline.config.load_project` reads and
checks what is written here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from pipeline.store import atomic_write_bytes


def relative_path(path: str | Path, base: Path) -> str:
    """``path`` (a file system path) relative to ``base`` when it lies inside it, else absolute."""
    path = Path(path).resolve()
    base = Path(base).resolve()
    try:
        return path.relative_to(base).as_posix()
    except ValueError:
        return str(path)


def video_entry(
    base: Path,
    video_id: str,
    path: str | Path,
    split: str,
    *,
    frames: tuple[int, int] | None = None,
    fps: float | None = None,
    labels: str | Path | None = None,
    keypoints_gt: str | Path | None = None,
    masks_gt: str | Path | None = None,
) -> dict[str, Any]:
    """One entry of a project file's ``videos``; paths relative to ``base`` where inside it.

    Parameters
    ----------
    base
        The folder of the project file.
    video_id, path, split
        The video's id, its file or frame folder (a file system path, as every path here),
        and ``train`` or ``test``.
    frames
        ``(start, stop)``: the video is only these frames of the file.
    fps
        Frame rate to record (``None``: read from the container).
    labels, keypoints_gt, masks_gt
        The video's side-input files.

    Returns
    -------
    dict
        ``id``, ``path``, ``split`` and those of ``frames``, ``fps``, ``labels``,
        ``keypoints_gt``, ``masks_gt`` that are given, in this order.
    """
    entry: dict[str, Any] = {"id": video_id, "path": relative_path(path, base), "split": split}
    if frames is not None:
        entry["frames"] = [int(frames[0]), int(frames[1])]
    if fps is not None:
        entry["fps"] = float(fps)
    for key, value in (("labels", labels), ("keypoints_gt", keypoints_gt), ("masks_gt", masks_gt)):
        if value is not None:
            entry[key] = relative_path(value, base)
    return entry


def project_document(
    agents: int,
    videos: Sequence[dict[str, Any]],
    *,
    workdir: str = "runs",
    device: str | None = None,
    stages: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """A new project document: ``workdir``, ``agents``, ``device``, ``videos``, ``stages``.

    ``device`` and ``stages`` are left out when ``None`` (the project's defaults apply).
    """
    doc: dict[str, Any] = {"workdir": workdir, "agents": int(agents)}
    if device is not None:
        doc["device"] = device
    doc["videos"] = list(videos)
    if stages is not None:
        doc["stages"] = stages
    return doc


def write_project_file(path: str | Path, doc: dict[str, Any], header: Sequence[str] = ()) -> Path:
    """Write ``doc`` as a project file at ``path``, atomically, keys in the document's order.

    Parameters
    ----------
    path
        The file to write (its folder is created if needed).
    doc
        The project document (see :func:`project_document`).
    header
        Comment lines for the top of the file, without the ``# ``.

    Returns
    -------
    Path
        ``path``.
    """
    text = "".join(f"# {line}\n" for line in header)
    text += yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)
    return atomic_write_bytes(path, text.encode())
