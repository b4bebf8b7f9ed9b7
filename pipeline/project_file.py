"""The one writer of project files (``project.yaml``): its document, its paths, its bytes.

Whatever writes a project file (``bkind import``, ``bkind synth``, ``bkind demo``, the
benchmarks) builds or edits the document as a dict and hands it to
:func:`write_project_file`, so every project file has the same layout: optional ``# ``
comment lines, then the keys in the order given (``workdir``, ``agents``, ``device``,
``videos``, ``stages`` for a new document from :func:`project_document`), block style,
written atomically. :func:`video_entry` builds one entry of ``videos`` with its paths
relative to the file's folder where they lie inside it (:func:`relative_path`), so that a
project folder can be moved as a whole. :func:`pipeline.config.load_project` reads and
checks what is written here; :func:`add_video` adds one video to an existing file and keeps
its comments.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from pipeline.store import atomic_path, atomic_write_bytes

log = logging.getLogger(__name__)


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


def add_video(
    path: Path, entry: dict[str, Any], check: Callable[[Path], None] | None = None
) -> None:
    """Append ``entry`` to the ``videos`` list of the project file ``path``, atomically.

    The entry is added to the file's text, so its comments and layout are kept; where that
    cannot be done exactly (a flow-style list, an unusual layout) the file is written again
    from its data, without comments, and a warning says so. ``check(candidate)`` is called
    on the new file before it replaces the old one (in the same folder, so relative paths
    resolve alike): whatever it raises leaves the project file unchanged.

    ``bkind predict`` adds its new video with this.
    """
    from pipeline.config import read_yaml

    text = path.read_text(encoding="utf-8")
    doc = read_yaml(path)
    expected = {**doc, "videos": [*doc["videos"], entry]}
    new = _append_entry_text(text, entry)
    if new is None or yaml.safe_load(new) != expected:
        log.warning("%s: rewriting the project file from its data: its comments are lost", path)
        new = yaml.safe_dump(expected, sort_keys=False)
    with atomic_path(path) as tmp:
        tmp.write_text(new, encoding="utf-8")
        if check is not None:
            check(tmp)


def _append_entry_text(text: str, entry: dict[str, Any]) -> str | None:
    """``text`` with ``entry`` inserted after the last item of its block ``videos`` list."""
    root = yaml.compose(text)
    if not isinstance(root, yaml.MappingNode):
        return None
    for key, value in root.value:
        if key.value != "videos" or not isinstance(value, yaml.SequenceNode):
            continue
        if value.flow_style or not value.value:
            return None
        indent = " " * value.start_mark.column  # the column of the items' dashes
        item = yaml.safe_dump([entry], sort_keys=False, default_flow_style=False)
        item = "".join(indent + line for line in item.splitlines(keepends=True))
        lines = text.splitlines(keepends=True)
        end = value.value[-1].end_mark
        # A block ends where the next token starts: the start of a later line, or the end
        # of the text (whose last line may lack its newline).
        at = end.line if end.column == 0 else end.line + 1
        first = value.value[-1].start_mark.line + 1
        while at > first and lines[at - 1].strip()[:1] in ("", "#"):
            at -= 1  # blank and comment lines after the list belong to what follows
        head = "".join(lines[:at])
        if head and not head.endswith("\n"):
            head += "\n"
        return head + item + "".join(lines[at:])
    return None
