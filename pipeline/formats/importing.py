"""Imported videos into a project: the project layout ``bkind import`` writes, and its helpers.

Every importer (:mod:`~pipeline.formats.calms21`, :mod:`~pipeline.formats.flyvsfly`,
:mod:`~pipeline.formats.sleap`, :mod:`~pipeline.formats.dlc`) turns its source into
:class:`ImportedVideo` objects and hands them to :func:`write_project`, which checks their
tables against their videos and writes the canonical project layout::

    PROJECT_DIR/project.yaml
    PROJECT_DIR/gt/<video>.keypoints.parquet   (the keypoints_gt contract)
    PROJECT_DIR/labels/<video>.parquet         (the labels contract)
    PROJECT_DIR/sources.csv                    (video id -> source file / sequence name)

Canonical keypoint tables are *rectangular*: one row per frame x agent x keypoint, with NaN
coordinates and ``visible = False`` where the source has no point, so that a reader can reshape
them without a join. Agents are integers 1..N in the order the source lists its animals.
Label tables hold one row per (frame, behaviour) for every behaviour other than ``other``
(frames without a row are ``other``, as the contract says); a frame may carry several
behaviours when the source annotates several at once (Fly vs. Fly).

:func:`import_pose` is the import of one video with one pose file (SLEAP, DeepLabCut);
:func:`pose_split` reads its ``--split`` / ``--test-fraction`` from the command line.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from pipeline.errors import UsageError
from pipeline.formats.pose import FormatError, Pose
from pipeline.input_tables import InputError
from pipeline.keypoints_gt import KEYPOINTS_GT, check_keypoints
from pipeline.labels import LABELS, check_labels
from pipeline.project_file import project_document, video_entry, write_project_file
from pipeline.store import atomic_path, write_table

if TYPE_CHECKING:
    import argparse

log = logging.getLogger(__name__)

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def sanitize_video_id(name: str, taken: set[str] | None = None) -> str:
    """A deterministic safe video id (``[A-Za-z0-9._-]+``, no leading dot) for ``name``.

    Runs of other characters become ``_``; leading dots are dropped. If the id is already in
    ``taken``, ``-2``, ``-3``, ... is appended; the result is added to ``taken``.
    """
    vid = _UNSAFE.sub("_", str(name)).lstrip(".")
    if not vid.strip("_"):
        vid = "video"
    if taken is not None:
        base, n = vid, 2
        while vid in taken:
            vid = f"{base}-{n}"
            n += 1
        taken.add(vid)
    return vid


@dataclass
class ImportedVideo:
    """One video of an import, ready to be written into a project.

    Attributes
    ----------
    id
        Safe video id.
    path
        The video file or frame folder.
    split
        ``train`` or ``test``.
    source
        Where the data came from (file, and sequence name where there is one); goes to
        ``sources.csv`` and the YAML header.
    keypoints
        keypoints_gt table, or ``None``.
    labels
        labels table, or ``None`` (no behaviour annotation).
    fps
        Frame rate to record in the YAML (``None``: read from the container).
    frames
        ``(start, stop)``: the video is only these frames of the file (the project's
        ``frames``); ``None``: all of it.
    """

    id: str
    path: Path
    split: str
    source: str
    keypoints: pa.Table | None = None
    labels: pa.Table | None = None
    fps: float | None = None
    frames: tuple[int, int] | None = None


def write_project(
    out_dir: str | Path,
    videos: Sequence[ImportedVideo],
    agents: int,
    stages: dict[str, dict[str, Any]] | None = None,
    header: Sequence[str] = (),
) -> Path:
    """Write imported videos into the canonical project layout under ``out_dir``.

    An existing ``project.yaml`` there is merged: videos with the same id are replaced, others
    kept; its ``stages`` and ``workdir`` are kept (the importer's ``stages`` only seed a new
    project), and ``agents`` becomes the larger of the two. Every file is written atomically.

    Parameters
    ----------
    out_dir
        The project folder (created if needed).
    videos
        The videos to write.
    agents
        Agents per video in this import.
    stages
        Stage settings for a new project (the dataset's published settings).
    header
        Comment lines for the top of the YAML (e.g. the label vocabulary).

    Returns
    -------
    Path
        The ``project.yaml``.
    """
    import yaml

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    yaml_path = out / "project.yaml"
    doc = project_document(agents, [], device="auto", stages=stages or None)
    if yaml_path.is_file():
        try:
            old = yaml.safe_load(yaml_path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise FormatError(
                f"{yaml_path}: existing project file is not valid YAML: {exc}"
            ) from exc
        if not isinstance(old, dict):
            raise FormatError(f"{yaml_path}: existing project file is not a mapping")
        log.info("merging into existing %s (its stages and workdir are kept)", yaml_path)
        doc = dict(old)
        doc["agents"] = max(int(old.get("agents", agents)), int(agents))
        doc.setdefault("videos", [])
        doc.setdefault("workdir", "runs")
    videos = [_checked(v) for v in videos]
    new_ids = {v.id for v in videos}
    entries = [v for v in (doc.get("videos") or []) if v.get("id") not in new_ids]
    sources = _read_sources(out / "sources.csv", keep=lambda vid: vid not in new_ids)

    for v in videos:
        labels = keypoints = None
        if v.labels is not None:
            labels = write_table(out / "labels" / f"{v.id}.parquet", v.labels, LABELS)
        if v.keypoints is not None:
            keypoints = write_table(
                out / "gt" / f"{v.id}.keypoints.parquet", v.keypoints, KEYPOINTS_GT
            )
        entries.append(
            video_entry(
                out,
                v.id,
                v.path,
                v.split,
                frames=v.frames,
                fps=v.fps,
                labels=labels,
                keypoints_gt=keypoints,
            )
        )
        sources.append({"video_id": v.id, "source": v.source})
    doc["videos"] = entries

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=["video_id", "source"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(sources)
    with atomic_path(out / "sources.csv") as tmp:
        tmp.write_text(buf.getvalue())

    header = [
        "bkind-multi project written by `bkind import`.",
        *header,
        "Video ids -> source files and sequence names: sources.csv",
    ]
    write_project_file(yaml_path, doc, header)
    log.info("wrote %s (%d videos)", yaml_path, len(entries))
    return yaml_path


def _checked(v: ImportedVideo) -> ImportedVideo:
    """``v`` with its tables checked against its video (the contracts' checks).

    Frame numbers well past the video's end, or points well outside its frames, are an error
    naming the source, the video and the numbers (a file of another video, or of the whole
    recording when the video is a part of it); a small overhang is a warning. Keypoint rows
    past the video's end are dropped, so the ground truth covers the video only.
    """
    from pipeline.video import Clip, probe

    source = v.path if v.frames is None else Clip(v.path, v.frames[0], v.frames[1])
    where = f"{v.source} (video {v.path}{'' if v.frames is None else f' {v.frames}'})"
    info = probe(source, v.fps)
    warnings: list[str] = []
    try:
        if v.labels is not None:
            warnings += check_labels(v.labels, where, v.id, info)
        if v.keypoints is not None:
            warnings += check_keypoints(v.keypoints, where, v.id, info)
    except InputError as exc:
        raise FormatError(str(exc)) from None
    for w in warnings:
        log.warning("%s", w)
    if v.keypoints is not None and info.n_frames > 0:
        keep = v.keypoints.column("frame").to_numpy(zero_copy_only=False) < info.n_frames
        if not keep.all():
            log.info(
                "%s: %d keypoint rows past frame %d dropped",
                v.id,
                int((~keep).sum()),
                info.n_frames - 1,
            )
            v = dataclasses.replace(v, keypoints=v.keypoints.filter(pa.array(keep)))
    return v


def _read_sources(path: Path, keep) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return [r for r in csv.DictReader(fh) if keep(r.get("video_id"))]


def unique_names(names: Sequence[str], what: str, path: Path) -> list[str]:
    """``names`` as a list, or a :class:`FormatError` naming the first name given twice.

    Two body parts (or nodes) of one name cannot be told apart: one would be dropped or
    both would become duplicate ground-truth rows.
    """
    names = [str(n) for n in names]
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise FormatError(f"{path}: {what} {n!r} appears twice; names must be unique")
        seen.add(n)
    return names


def require_file(path: str | Path, what: str) -> Path:
    """``path`` as a Path if it is an existing file, else a :class:`FormatError` naming it."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FormatError(f"{path}: {what} does not exist")
    return path


def video_stem_matches(folder: Path, stem: str) -> Path | None:
    """The video file ``stem.<ext>`` or frame folder ``stem/`` in ``folder``, if present."""
    for ext in (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".MP4", ".AVI"):
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    p = folder / stem
    if p.is_dir() and any(
        f.suffix.lower() in (".png", ".jpg", ".jpeg") for f in p.iterdir() if f.is_file()
    ):
        return p
    return None


def pose_split(args: argparse.Namespace) -> str:
    """The ``--split`` of a one-video import's command line (default ``train``).

    Raises
    ------
    UsageError
        When ``--test-fraction`` is given too (it makes both splits).
    """
    if args.test_fraction is not None and args.split is not None:
        raise UsageError(f"bkind import {args.format}: give --split or --test-fraction, not both")
    return args.split or "train"


def import_pose(
    pose: Pose,
    src: Path,
    video: str | Path,
    out_dir: str | Path,
    video_id: str | None,
    split: str,
    stages: dict | None,
    kind: str,
    source: str | None = None,
    test_fraction: float | None = None,
) -> Path:
    """Write one video with ``pose`` as its ground truth into a project (SLEAP and DLC imports).

    Parameters
    ----------
    pose
        The video's keypoints (agents already selected).
    src
        The file they came from (recorded in ``sources.csv``).
    video
        The video file or frame folder.
    out_dir
        The project folder (created, or merged into).
    video_id
        Safe id for the video; default: the sanitised file stem of ``video``.
    split
        ``train`` or ``test``.
    stages
        Stage settings for a new project.
    kind
        Format name for the YAML header comment.
    source
        What to record in ``sources.csv`` (default: the absolute path of ``src``).
    test_fraction
        Cut the video in two instead (``split`` is then ignored): ``<id>_train``, its first
        frames, and ``<id>_test``, the last ``test_fraction`` of them, as frame ranges of the
        same file (nothing re-encoded). The keypoint regression is fitted on train videos and
        scored on test videos, so this makes one labelled video a scorable project.

    Returns
    -------
    Path
        The ``project.yaml``.
    """
    video = Path(video).expanduser()
    if not video.exists():
        raise FormatError(f"{video}: video file or frame folder does not exist")
    if split not in ("train", "test"):
        raise FormatError(f"split must be 'train' or 'test', got {split!r}")
    vid = sanitize_video_id(video_id or video.stem)
    if video_id is not None and vid != video_id:
        raise FormatError(
            f"video id {video_id!r} is not safe ([A-Za-z0-9._-], not starting with '.')"
        )
    header = [
        f"{kind} {src.name}: agents 1..{pose.n_agents} = {', '.join(pose.agent_names)}; "
        f"keypoints {', '.join(pose.keypoint_names)}."
    ]
    src_text = source or str(src.resolve())
    if test_fraction is None:
        item = ImportedVideo(vid, video, split, src_text, keypoints=pose.keypoints_table(vid))
        return write_project(out_dir, [item], agents=pose.n_agents, stages=stages, header=header)
    if not 0 < test_fraction < 1:
        raise FormatError(f"test fraction must be between 0 and 1, got {test_fraction}")
    from pipeline.video import probe

    n = probe(video).n_frames
    cut = round(n * (1 - test_fraction))
    if not 0 < cut < n:
        raise FormatError(
            f"{video}: {n} frames cannot be cut into train and test parts at {test_fraction}"
        )
    items = []
    for part, (a, b) in (("train", (0, cut)), ("test", (cut, n))):
        sel = (pose.frames >= a) & (pose.frames < b)
        clip = Pose(
            pose.xy[sel],
            list(pose.keypoint_names),
            list(pose.agent_names),
            pose.frames[sel] - a,
            None if pose.scores is None else pose.scores[sel],
        )
        pid = f"{vid}_{part}"
        items.append(
            ImportedVideo(
                pid, video, part, src_text, keypoints=clip.keypoints_table(pid), frames=(a, b)
            )
        )
    header.append(
        f"Frames 0..{cut - 1} of {video.name} are {vid}_train, {cut}..{n - 1} {vid}_test (scored)."
    )
    return write_project(out_dir, items, agents=pose.n_agents, stages=stages, header=header)
