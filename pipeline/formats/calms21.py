"""CalMS21 task 1 (classic classification) as published: JSON keypoints and labels, MP4 videos.

Layout of ``calms21_task1_{train,test}.json`` (Sun et al., CalMS21, NeurIPS 2021 datasets)::

    {"annotator-id_0": {
        "<sequence name, e.g. task1/train/mouse001_task1_annotator1>": {
            "keypoints":   [T][2 mice][2 (x, y)][7 keypoints]   pixels of the 1024x570 frame,
            "scores":      [T][2 mice][7]                       MARS pose confidences,
            "annotations": [T]                                  class index per frame,
            "metadata":    {"annotator-id": 0,
                            "vocab": {"attack": 0, "investigation": 1, "mount": 2, "other": 3}}},
        ...}}

Keypoint order: nose, left ear, right ear, neck, left hip, right hip, tail base. Mouse 0 is the
resident (black, agent 1), mouse 1 the intruder (white, agent 2). Frames are at 30 Hz. The
videos of the release lie in ``task1_videos_mp4/{train,test}/<stem>.mp4``, where ``<stem>`` is
the last component of the sequence name; a folder ``<stem>/`` of extracted frames (from the
``.seq`` release) is accepted in its place.

The whole JSON is parsed at once (the standard library has no streaming parser); each
sequence's lists are dropped as soon as they are converted, so the peak is about the parsed
file: 49 MB per 20k frames measured (``benchmarks/formats_speed.py``), so roughly 1.3 GB for the
507k-frame training file.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.formats.importing import (
    ImportedVideo,
    sanitize_video_id,
    video_stem_matches,
    write_project,
)
from pipeline.formats.pose import FormatError, Pose
from pipeline.labels import labels_table

if TYPE_CHECKING:
    import argparse

log = logging.getLogger(__name__)

KEYPOINT_NAMES = ["nose", "left ear", "right ear", "neck", "left hip", "right hip", "tail base"]
AGENT_NAMES = ["resident", "intruder"]
VOCAB = {"attack": 0, "investigation": 1, "mount": 2, "other": 3}
ANNOTATOR_KEY = "annotator-id_0"
FPS = 30.0
FILES = {"train": "calms21_task1_train.json", "test": "calms21_task1_test.json"}
PAPER_STAGES = {
    # CalMS21 films a black resident with a white intruder: with one polarity, the
    # background segmenter would find only one of them.
    "segment": {"polarity": "both"},
    "discover": {"keypoints": 10, "image_size": 256, "frame_gap": 6, "batch_size": 5, "lr": 0.001},
}
"""The B-KinD-multi paper's CalMS21 settings (K=10, 256 px, frame gap 6, batch 5, lr 1e-3), and
segmentation of animals of both kinds (a black and a white mouse)."""


@dataclass
class Calms21Sequence:
    """One CalMS21 sequence: pose of both mice and the per-frame behaviour names."""

    name: str
    pose: Pose
    behaviors: list[str]


def read_calms21(path: str | Path) -> list[Calms21Sequence]:
    """Read one task-1 JSON file into :class:`Calms21Sequence` objects.

    Raises
    ------
    FormatError
        Naming the file (and sequence) for a truncated or non-JSON file, a file of another
        task (no ``annotator-id_0`` key, another vocabulary), a missing key or a wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: CalMS21 file does not exist")
    try:
        with open(path) as fh:
            data = json.load(fh)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{path}: not valid JSON at line {exc.lineno} column {exc.colno} ({exc.msg}); "
            "the file is truncated or not a CalMS21 JSON"
        ) from exc
    except UnicodeDecodeError as exc:
        raise FormatError(f"{path}: not a text (JSON) file") from exc
    if not isinstance(data, dict) or ANNOTATOR_KEY not in data:
        keys = (
            ", ".join(map(repr, list(data)[:5])) if isinstance(data, dict) else type(data).__name__
        )
        raise FormatError(
            f"{path}: missing key {ANNOTATOR_KEY!r} (found {keys}); this is not a CalMS21 task 1 "
            "file (task 2 files hold annotator-id_1..5, task 3 files one key per behaviour)"
        )
    sequences = data[ANNOTATOR_KEY]
    if not isinstance(sequences, dict) or not sequences:
        raise FormatError(f"{path}: {ANNOTATOR_KEY!r} holds no sequences")
    out = []
    for name in list(sequences):
        out.append(_read_sequence(path, name, sequences.pop(name)))
    return out


def _read_sequence(path: Path, name: str, seq: object) -> Calms21Sequence:
    where = f"{path}: sequence {name!r}"
    if not isinstance(seq, dict):
        raise FormatError(f"{where}: expected a mapping with keypoints, annotations, metadata")
    for key in ("keypoints", "scores", "annotations", "metadata"):
        if key not in seq:
            raise FormatError(f"{where}: missing key {key!r}")
    vocab = seq["metadata"].get("vocab") if isinstance(seq["metadata"], dict) else None
    if vocab is None:
        raise FormatError(f"{where}: missing key 'metadata.vocab'")
    if not isinstance(vocab, dict) or set(vocab) != set(VOCAB):
        raise FormatError(
            f"{where}: metadata.vocab {vocab!r} is not task 1's {VOCAB!r}; "
            "is this a file of another CalMS21 task?"
        )
    try:
        kp = np.asarray(seq["keypoints"], dtype=np.float64)
        scores = np.asarray(seq["scores"], dtype=np.float64)
        ann = np.asarray(seq["annotations"], dtype=np.int64)
    except (ValueError, TypeError) as exc:
        raise FormatError(
            f"{where}: keypoints, scores or annotations are not regular arrays ({exc})"
        ) from exc
    n = kp.shape[0] if kp.ndim else 0
    if kp.shape != (n, 2, 2, 7) or n == 0:
        raise FormatError(f"{where}: key 'keypoints' has shape {kp.shape}, expected (T, 2, 2, 7)")
    if scores.shape != (n, 2, 7):
        raise FormatError(f"{where}: key 'scores' has shape {scores.shape}, expected ({n}, 2, 7)")
    if ann.shape != (n,):
        raise FormatError(f"{where}: key 'annotations' has shape {ann.shape}, expected ({n},)")
    names = {int(i): b for b, i in vocab.items()}
    bad = sorted(set(np.unique(ann).tolist()) - set(names))
    if bad:
        raise FormatError(f"{where}: annotations use class index(es) {bad} not in metadata.vocab")
    # [T][mouse][xy][keypoint] -> (T, mouse, keypoint, xy)
    pose = Pose(kp.transpose(0, 1, 3, 2), list(KEYPOINT_NAMES), list(AGENT_NAMES), scores=scores)
    return Calms21Sequence(name=name, pose=pose, behaviors=[names[int(i)] for i in ann])


def find_files(root: Path) -> dict[str, Path]:
    """The task-1 JSON files under ``root`` (or ``root`` itself if it is one), by split."""
    root = Path(root).expanduser()
    if root.is_file():
        split = next((s for s in FILES if s in root.name), None)
        if split is None:
            raise FormatError(
                f"{root}: cannot tell the split from the name (expected {FILES['train']} or {FILES['test']})"
            )
        return {split: root}
    if not root.is_dir():
        raise FormatError(f"{root}: CalMS21 folder does not exist")
    found = {}
    for split, fname in FILES.items():
        for cand in (root / fname, root / "task1_classic_classification" / fname):
            if cand.is_file():
                found[split] = cand
                break
    if not found:
        raise FormatError(
            f"{root}: no {FILES['train']} or {FILES['test']} here or in task1_classic_classification/"
        )
    return found


def find_video(videos_dir: Path, split: str, stem: str) -> Path | None:
    """The video (or frame folder) of sequence ``stem`` in the release layout, if present."""
    for folder in (
        videos_dir / "task1_videos_mp4" / split,
        videos_dir / split,
        videos_dir,
    ):
        if folder.is_dir():
            hit = video_stem_matches(folder, stem)
            if hit is not None:
                return hit
    return None


def import_calms21(
    root: str | Path,
    out_dir: str | Path,
    videos_dir: str | Path | None = None,
    skip_missing_videos: bool = False,
) -> Path:
    """Import CalMS21 task 1 into a project folder (keypoints, labels, paper settings).

    Parameters
    ----------
    root
        Folder with ``calms21_task1_{train,test}.json`` (or one of those files).
    out_dir
        The project folder to write.
    videos_dir
        Folder in which ``task1_videos_mp4/`` lies (default: ``root``).
    skip_missing_videos
        Leave out sequences without a video (listed in the log); without it they are an error.

    Returns
    -------
    Path
        The written ``project.yaml``.
    """
    files = find_files(Path(root))
    base = Path(root).expanduser()
    videos_dir = (
        Path(videos_dir).expanduser() if videos_dir else (base if base.is_dir() else base.parent)
    )
    taken: set[str] = set()
    videos: list[ImportedVideo] = []
    missing: list[str] = []
    for split, path in files.items():
        log.info("reading %s", path)
        for seq in read_calms21(path):
            stem = seq.name.replace("\\", "/").rstrip("/").split("/")[-1]
            video = find_video(videos_dir, split, stem)
            if video is None:
                missing.append(f"{split}/{stem}")
                continue
            vid = sanitize_video_id(stem, taken)
            videos.append(
                ImportedVideo(
                    id=vid,
                    path=video,
                    split=split,
                    source=f"{path.name}:{seq.name}",
                    keypoints=seq.pose.keypoints_table(vid),
                    labels=labels_table(vid, seq.pose.frames, seq.behaviors),
                    fps=FPS,
                )
            )
    if missing:
        listing = ", ".join(missing[:20]) + (
            f", ... ({len(missing)} in all)" if len(missing) > 20 else ""
        )
        where = videos_dir / "task1_videos_mp4"
        if not skip_missing_videos:
            raise FormatError(
                f"{len(missing)} CalMS21 sequence(s) have no video under {where}/<split>/: "
                f"{listing}; pass --skip-missing-videos to import the others"
            )
        log.warning("skipping %d sequence(s) without a video: %s", len(missing), listing)
    if not videos:
        raise FormatError(f"no CalMS21 sequence with a video under {videos_dir}")
    header = [
        "CalMS21 task 1: agent 1 = resident (mouse 0), agent 2 = intruder (mouse 1).",
        f"Keypoints: {', '.join(KEYPOINT_NAMES)}. Behaviours: attack, investigation, mount "
        "(unlabelled frames are 'other').",
    ]
    return write_project(out_dir, videos, agents=2, stages=PAPER_STAGES, header=header)


def run_import(args: argparse.Namespace) -> Path:
    """``bkind import calms21`` (:data:`pipeline.formats.IMPORTS`): :func:`import_calms21`."""
    return import_calms21(args.src, args.out, args.videos, args.skip_missing_videos)
