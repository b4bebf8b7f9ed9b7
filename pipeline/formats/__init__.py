"""Readers and writers of the ecosystem's pose and behaviour formats.

One module per external format (:mod:`~pipeline.formats.calms21`,
:mod:`~pipeline.formats.flyvsfly`, :mod:`~pipeline.formats.sleap`,
:mod:`~pipeline.formats.dlc`, :mod:`~pipeline.formats.overlay_video`). They all meet in two
places defined here:

* :class:`Pose`, a dense array of keypoints ``(n_frames, n_agents, n_keypoints, 2)`` with names
  and optional per-point scores: what every reader returns and every writer takes;
* :func:`write_project`, which turns imported videos into the canonical project layout::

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
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import BkindError
from pipeline.input_tables import InputError
from pipeline.keypoints_gt import KEYPOINTS_GT, check_keypoints
from pipeline.labels import LABELS, check_labels
from pipeline.project_file import project_document, video_entry, write_project_file
from pipeline.store import atomic_path, write_table

log = logging.getLogger(__name__)

FORMATS = ("calms21", "flyvsfly", "sleap", "dlc")
"""The source formats ``bkind import`` understands."""

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


class FormatError(BkindError):
    """A source file is missing, truncated or not in the layout its format promises."""


@dataclass
class Pose:
    """Dense keypoints of one video.

    Attributes
    ----------
    xy
        ``(n_frames, n_agents, n_keypoints, 2)`` float, pixels of the video frame; NaN where a
        point is missing. Row ``i`` is video frame ``frames[i]``.
    keypoint_names
        One name per keypoint, as the source spells them.
    agent_names
        One name per agent (track / individual / mouse), in agent order 1..N.
    frames
        ``(n_frames,)`` int video frame indices; ``None`` means ``0..n_frames-1``.
    scores
        ``(n_frames, n_agents, n_keypoints)`` per-point confidence, or ``None``.
    """

    xy: np.ndarray
    keypoint_names: list[str]
    agent_names: list[str]
    frames: np.ndarray | None = None
    scores: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64)
        if self.xy.ndim != 4 or self.xy.shape[-1] != 2:
            raise ValueError(f"Pose.xy must be (frames, agents, keypoints, 2), got {self.xy.shape}")
        n_frames, n_agents, n_kp, _ = self.xy.shape
        if len(self.keypoint_names) != n_kp:
            raise ValueError(f"{len(self.keypoint_names)} keypoint names for {n_kp} keypoints")
        if len(self.agent_names) != n_agents:
            raise ValueError(f"{len(self.agent_names)} agent names for {n_agents} agents")
        self.frames = (
            np.arange(n_frames, dtype=np.int64)
            if self.frames is None
            else np.asarray(self.frames, dtype=np.int64)
        )
        if self.frames.shape != (n_frames,):
            raise ValueError(f"Pose.frames must have shape ({n_frames},), got {self.frames.shape}")
        if self.scores is not None:
            self.scores = np.asarray(self.scores, dtype=np.float64)
            if self.scores.shape != self.xy.shape[:3]:
                raise ValueError(
                    f"Pose.scores must have shape {self.xy.shape[:3]}, got {self.scores.shape}"
                )

    @property
    def n_frames(self) -> int:
        return self.xy.shape[0]

    @property
    def n_agents(self) -> int:
        return self.xy.shape[1]

    @property
    def n_keypoints(self) -> int:
        return self.xy.shape[2]

    def dense_frames(self) -> Pose:
        """The same pose with one row per frame ``0..max(frames)`` (NaN where absent).

        The SLEAP analysis layout and DeepLabCut's per-frame tables index rows by video frame,
        so sparse frames are spread out before writing.
        """
        n = int(self.frames.max()) + 1 if self.n_frames else 0
        if self.n_frames == n and np.array_equal(self.frames, np.arange(n)):
            return self
        if self.frames.min(initial=0) < 0:
            raise ValueError(f"negative frame index {int(self.frames.min())}")
        xy = np.full((n, self.n_agents, self.n_keypoints, 2), np.nan)
        xy[self.frames] = self.xy
        scores = None
        if self.scores is not None:
            scores = np.full((n, self.n_agents, self.n_keypoints), np.nan)
            scores[self.frames] = self.scores
        return Pose(xy, list(self.keypoint_names), list(self.agent_names), None, scores)

    def keypoints_table(self, video_id: str) -> pa.Table:
        """The canonical keypoints_gt table of this pose (one row per frame x agent x keypoint).

        ``visible`` is True where both coordinates are finite (the sources mark a missing or
        invisible point with NaN coordinates).
        """
        vis = np.isfinite(self.xy).all(axis=-1)
        n_f, n_a, n_k = self.xy.shape[:3]
        frame = np.repeat(self.frames.astype(np.int32), n_a * n_k)
        agent = np.tile(np.repeat(np.arange(1, n_a + 1, dtype=np.int16), n_k), n_f)
        names = np.tile(np.arange(n_k), n_f * n_a)
        keypoint = pa.DictionaryArray.from_arrays(
            pa.array(names, pa.int32()), pa.array(self.keypoint_names, pa.string())
        ).cast(pa.string())
        xy = self.xy.reshape(-1, 2).astype(np.float32)
        return pa.table(
            {
                "video_id": pa.array([video_id] * len(frame), pa.string()),
                "frame": pa.array(frame, pa.int32()),
                "agent": pa.array(agent, pa.int16()),
                "keypoint": keypoint,
                "x": pa.array(xy[:, 0], pa.float32()),
                "y": pa.array(xy[:, 1], pa.float32()),
                "visible": pa.array(vis.reshape(-1), pa.bool_()),
            }
        )


LIKELIHOOD_TOLERANCE = 0.1
"""The exported likelihood's tolerance, as a fraction of the animal's body length."""


def export_likelihood(
    var_x: np.ndarray,
    var_y: np.ndarray,
    cov_xy: np.ndarray,
    body_length: float,
    tolerance: float = LIKELIHOOD_TOLERANCE,
) -> np.ndarray:
    """The likelihood written into DeepLabCut and SLEAP exports, in [0, 1], from the heatmap's spread.

    The raw ``confidence`` of the heatmaps table is the peak of the spatial softmax, which
    shrinks with the heatmap's size (median 0.11 in the demo), so the ecosystem's thresholds
    (movement's ``filter_by_confidence`` 0.6, DeepLabCut's ``pcutoff`` 0.6, keypoint-moseq's
    ``conf_threshold`` 0.5) would drop nearly every point. The exported value is instead the
    chance that the heatmap puts the point within ``r = tolerance * body_length`` pixels of the
    reported keypoint (the PCK@0.1 radius of pose estimation, with the body length as the
    scale), with the heatmap taken as the Gaussian of its covariance and widened to its widest
    axis, so the value is a lower bound::

        likelihood = 1 - exp(-r**2 / (2 * lambda_max))

    where ``lambda_max`` is the larger eigenvalue of ``[[var_x, cov_xy], [cov_xy, var_y]]``.
    A likelihood of 0.6 or more means ``sqrt(lambda_max) <= 0.739 r``: at least 60 % of the
    heatmap's mass lies within a tenth of a body length of the point, which is what
    bkind-multi calls a confident keypoint.

    Parameters
    ----------
    var_x, var_y, cov_xy
        The heatmap's covariance in frame pixels squared (heatmaps contract), any shape.
    body_length
        The animal's length in pixels (the export uses the median mask major axis of the video).
    tolerance
        ``r`` as a fraction of ``body_length``.

    Returns
    -------
    numpy.ndarray
        float64 in [0, 1]; NaN where the covariance is NaN (an absent agent).
    """
    if not (np.isfinite(body_length) and body_length > 0):
        raise ValueError(f"body length must be a positive number of pixels, got {body_length}")
    vx, vy, c = (np.asarray(a, dtype=np.float64) for a in (var_x, var_y, cov_xy))
    lam = (vx + vy) / 2 + np.sqrt(((vx - vy) / 2) ** 2 + c**2)
    radius = tolerance * body_length
    with np.errstate(divide="ignore"):
        return 1.0 - np.exp(-(radius**2) / (2 * np.maximum(lam, 0.0)))


def pose_from_table(table: Any, video_id: str | None = None, score: str = "confidence") -> Pose:
    """Build a :class:`Pose` from a long keypoints table (keypoints_gt or heatmaps contract).

    Parameters
    ----------
    table
        pandas DataFrame or Arrow table with ``frame``, ``agent``, ``keypoint``, ``x``, ``y``
        and optionally a score column.
    video_id
        Keep only rows of this video (when the table has a ``video_id`` column).
    score
        The column used as the per-point score, when the table has it.

    Returns
    -------
    Pose
        Frames ``0..max(frame)`` (rows for absent frames are NaN); integer agents and keypoints
        in sorted order, named ``agent<N>`` and ``kp<K>``; string ones in order of appearance,
        named as they are.

    Raises
    ------
    FormatError
        For a missing column, no rows, a negative frame or a repeated (frame, agent, keypoint).
    """
    df = table.to_pandas() if isinstance(table, pa.Table) else table
    missing = [c for c in ("frame", "agent", "keypoint", "x", "y") if c not in df.columns]
    if missing:
        raise FormatError(f"keypoint table lacks column(s) {', '.join(missing)}")
    if video_id is not None and "video_id" in df.columns:
        df = df[df["video_id"] == video_id]
    if df.empty:
        raise FormatError(
            f"keypoint table has no rows{f' for video {video_id!r}' if video_id else ''}"
        )
    if (df["frame"] < 0).any():
        raise FormatError(f"keypoint table has negative frame {int(df['frame'].min())}")
    dup = df.duplicated(["frame", "agent", "keypoint"])
    if dup.any():
        r = df[dup].iloc[0]
        raise FormatError(
            f"keypoint table repeats frame {r['frame']}, agent {r['agent']}, keypoint {r['keypoint']}"
        )
    agents, a_idx = _ordered_codes(df["agent"])
    keypoints, k_idx = _ordered_codes(df["keypoint"])
    n_frames = int(df["frame"].max()) + 1
    f_idx = df["frame"].to_numpy().astype(np.int64)
    xy = np.full((n_frames, len(agents), len(keypoints), 2), np.nan)
    xy[f_idx, a_idx, k_idx, 0] = df["x"].to_numpy()
    xy[f_idx, a_idx, k_idx, 1] = df["y"].to_numpy()
    scores = None
    if score in df.columns:
        scores = np.full((n_frames, len(agents), len(keypoints)), np.nan)
        scores[f_idx, a_idx, k_idx] = df[score].to_numpy()
    kp_names = [f"kp{int(k)}" if np.issubdtype(type(k), np.integer) else str(k) for k in keypoints]
    agent_names = [
        f"agent{int(a)}" if np.issubdtype(type(a), np.integer) else str(a) for a in agents
    ]
    return Pose(xy, kp_names, agent_names, None, scores)


def _ordered_codes(col) -> tuple[np.ndarray, np.ndarray]:
    """Distinct values (sorted if numeric, else in order of appearance) and each row's index."""
    import pandas as pd

    if pd.api.types.is_numeric_dtype(col.dtype):
        values = np.sort(col.unique())
        return values, np.searchsorted(values, col.to_numpy())
    codes, values = pd.factorize(col, sort=False)
    return np.asarray(values), codes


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
