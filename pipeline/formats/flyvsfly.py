"""Fly vs. Fly / FlyTracker: per-movie ``*_track.mat`` and ``*_actions.mat`` files.

Layout (FlyTracker, Eyjolfsdottir et al. 2014; the variable names are those FlyTracker's
``tracker`` and ``visualizer`` save):

``<movie>_track.mat`` (also ``<movie>-track.mat``)
    a struct ``trk`` with ``names``, a cell array of field names (``'pos x'``, ``'pos y'``,
    ``'ori'``, ..., ``'wing l x'``, ``'wing l y'``, ``'wing r x'``, ``'wing r y'``, ...,
    ``'leg 1 x'`` ... ``'leg 6 y'``, ...), and ``data``, a double array
    ``[n_flies, n_frames, n_fields]`` in pixels, NaN where the tracker found nothing.
``<movie>_actions.mat`` (also ``<movie>-actions.mat``)
    ``behs``, a cell array of behaviour names (``'lunge'``, ``'wing threat'``, ``'tussle'``, ...),
    and ``bouts``, a cell array ``{n_flies, n_behs}``; each cell a matrix with one row per bout,
    ``[start, end, flag, ...]``: 1-based inclusive frame numbers (as FlyTracker's
    ``FlyTrackerBouts2LabelIdx`` reads them) and an annotator flag.

Files saved with ``-v7.3`` are HDF5 and read with h5py (MATLAB stores them column-major, so
every array is transposed back; cells are object references, strings uint16 code units);
older ones are read with :func:`scipy.io.loadmat`.

Assumptions (stated because the layout above is FlyTracker's, not a formal spec):

* ground-truth keypoints are the tracked points: body centre (``pos``) as ``body``, the two
  wing tips and the six leg tips, each kept only when both its x and y fields are present;
* every bout is a label, whatever its flag (the flag marks annotator uncertainty, and dropping
  uncertain bouts is a choice for the evaluation, not for the import);
* fly ``i`` (row ``i`` of ``trk.data``) is agent ``i + 1`` and is the same fly as row ``i`` of
  ``bouts``;
* the split comes from a folder name on the path below the root (``train``/``training``,
  ``test``/``testing``; ``val``/``validation`` movies join the training split, since the
  protocol has no validation step), else from ``split=`` (``--split``);
* the video is the file ``<movie>.<ext>`` or frame folder ``<movie>/`` next to the track file,
  else the only video file in that folder; Norpix ``.seq`` files must first be converted
  (OpenCV cannot read them).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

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

PAPER_STAGES = {"discover": {"keypoints": 10, "frame_gap": 3}, "classify": {"multilabel": True}}
"""The B-KinD-multi paper's Fly vs. Fly settings (K=10, frame gap 3). The two flies' bouts
overlap (one lunges while the other wing-threatens), so frames can carry several behaviours and
the classifier is multi-label (per-behaviour AP, as the paper's MAP)."""

POINTS = (
    [("body", "pos")]
    + [(f"wing {s}", f"wing {s}") for s in ("l", "r")]
    + [(f"leg {i}", f"leg {i}") for i in range(1, 7)]
)
"""(keypoint name, FlyTracker field prefix) of the ground-truth points."""

_SPLIT_DIRS = {
    "train": "train",
    "training": "train",
    "test": "test",
    "testing": "test",
    "val": "train",
    "validation": "train",
}
_TRACK_RE = re.compile(r"^(?P<movie>.+)[-_]track\.mat$")
_VIDEO_EXT = (".mp4", ".avi", ".mov", ".mkv", ".m4v")


# ------------------------------------------------------------------ MATLAB files


def load_mat(path: str | Path) -> dict[str, Any]:
    """The variables of a MATLAB file as numpy values (v5 via scipy, v7.3 via h5py).

    Structs become dicts, cell arrays object arrays (in MATLAB's shape), char arrays ``str``.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: MATLAB file does not exist")
    if h5py.is_hdf5(path):
        with h5py.File(path, "r") as f:
            return {k: _h5_value(f, f[k]) for k in f if not k.startswith("#")}
    import scipy.io
    from scipy.io.matlab import MatReadError

    try:
        raw = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=True)
    except (MatReadError, ValueError, TypeError, IndexError, OSError, NotImplementedError) as exc:
        raise FormatError(f"{path}: not a readable MATLAB file ({exc})") from exc
    return {k: _v5_value(v) for k, v in raw.items() if not k.startswith("__")}


def _v5_value(v: Any) -> Any:
    if isinstance(v, np.ndarray) and v.dtype.names:  # struct array; FlyTracker saves 1x1
        return {n: _v5_value(v[n][0, 0]) if v.size == 1 else v[n] for n in v.dtype.names}
    if isinstance(v, np.ndarray) and v.dtype == object:  # cell array
        out = np.empty(v.shape, dtype=object)
        for idx in np.ndindex(v.shape):
            out[idx] = _v5_value(v[idx])
        return out
    if isinstance(v, np.ndarray) and v.dtype.kind == "U":
        return "".join(v.ravel().tolist()) if v.size else ""
    return v


def _h5_value(f: Any, obj: Any) -> Any:
    import h5py

    if isinstance(obj, h5py.Group):
        return {k: _h5_value(f, obj[k]) for k in obj}
    cls = obj.attrs.get("MATLAB_class", b"")
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    if obj.attrs.get("MATLAB_empty", 0):
        return "" if cls == "char" else np.zeros((0, 0))
    data = obj[()]
    if obj.dtype == h5py.ref_dtype or cls == "cell":
        out = np.empty(data.shape, dtype=object)
        for idx in np.ndindex(data.shape):
            out[idx] = _h5_value(f, f[data[idx]])
        return out.T
    if cls == "char":
        return "".join(chr(c) for c in np.asarray(data).T.ravel())
    return np.asarray(data).T


def _cell_strings(v: Any, where: str) -> list[str]:
    """A cell array (or list) of strings as a flat list."""
    if isinstance(v, str):
        return [v]
    arr = np.asarray(v, dtype=object).ravel()
    out = []
    for x in arr:
        if isinstance(x, np.ndarray):
            x = "".join(np.asarray(x).ravel().tolist()) if x.size else ""
        if not isinstance(x, str):
            raise FormatError(
                f"{where}: expected a cell array of strings, found {type(x).__name__}"
            )
        out.append(x.strip())
    return out


# ------------------------------------------------------------------ track and actions


@dataclass
class Track:
    """A FlyTracker track file: field names and the ``[n_flies, n_frames, n_fields]`` data."""

    names: list[str]
    data: np.ndarray

    def field(self, name: str) -> np.ndarray:
        """``(n_flies, n_frames)`` values of one field."""
        return self.data[:, :, self.names.index(name)]

    def pose(self) -> Pose:
        """The tracked points (see the module docstring) as a :class:`Pose`."""
        names, cols = [], []
        for kp, prefix in POINTS:
            if f"{prefix} x" in self.names and f"{prefix} y" in self.names:
                names.append(kp)
                cols.append(np.stack([self.field(f"{prefix} x"), self.field(f"{prefix} y")], -1))
        # (flies, frames, 2) per point -> (frames, flies, points, 2)
        xy = np.stack(cols, axis=2).transpose(1, 0, 2, 3)
        agents = [f"fly{i + 1}" for i in range(self.data.shape[0])]
        return Pose(xy, names, agents)


def read_track(path: str | Path) -> Track:
    """Read a FlyTracker ``*_track.mat``; a :class:`FormatError` names a missing field."""
    path = Path(path)
    mat = load_mat(path)
    if "trk" not in mat:
        raise FormatError(f"{path}: missing variable 'trk' (found {', '.join(mat) or 'none'})")
    trk = mat["trk"]
    if not isinstance(trk, dict):
        raise FormatError(f"{path}: 'trk' is not a struct")
    for key in ("names", "data"):
        if key not in trk:
            raise FormatError(f"{path}: missing field 'trk.{key}'")
    names = _cell_strings(trk["names"], f"{path}: trk.names")
    data = np.asarray(trk["data"], dtype=np.float64)
    if data.ndim == 2 and len(names) == data.shape[1]:
        data = data[None]  # MATLAB drops a trailing singleton: [1, n_frames, n_fields] for one fly
    if data.ndim != 3 or data.shape[2] != len(names):
        raise FormatError(
            f"{path}: trk.data has shape {data.shape}, expected [n_flies, n_frames, {len(names)}] "
            "(one field per entry of trk.names)"
        )
    missing = [f"{p} {c}" for _, p in POINTS[:1] for c in "xy" if f"{p} {c}" not in names]
    if missing:
        raise FormatError(f"{path}: trk.names lacks {', '.join(map(repr, missing))}")
    return Track(names=names, data=data)


def read_actions(
    path: str | Path, n_flies: int, n_frames: int
) -> tuple[list[str], np.ndarray, list[str]]:
    """Read a FlyTracker ``*_actions.mat`` into per-frame behaviour rows.

    Parameters
    ----------
    path
        The actions file.
    n_flies, n_frames
        Size of the movie's track (bouts beyond its last frame are clipped with a warning).

    Returns
    -------
    (behs, frames, behaviors)
        The behaviour names of the file, and parallel lists of 0-based frame indices and
        behaviour names, one entry per labelled (fly, frame, behaviour).
    """
    path = Path(path)
    mat = load_mat(path)
    for key in ("behs", "bouts"):
        if key not in mat:
            raise FormatError(
                f"{path}: missing variable {key!r} (found {', '.join(mat) or 'none'})"
            )
    behs = _cell_strings(mat["behs"], f"{path}: behs")
    bouts = np.asarray(mat["bouts"], dtype=object)
    if bouts.ndim != 2 or bouts.shape[1] != len(behs):
        if bouts.ndim == 2 and bouts.shape[0] == len(behs) and bouts.shape[1] == n_flies:
            bouts = bouts.T  # saved as {n_behs, n_flies}
        else:
            raise FormatError(
                f"{path}: bouts has shape {bouts.shape}, expected {{n_flies, {len(behs)}}} "
                "(one column per entry of behs)"
            )
    if bouts.shape[0] > n_flies:
        raise FormatError(f"{path}: bouts has {bouts.shape[0]} flies, the track has {n_flies}")
    frames: list[np.ndarray] = []
    names: list[str] = []
    clipped = 0
    for fly in range(bouts.shape[0]):
        for b, beh in enumerate(behs):
            cell = np.asarray(bouts[fly, b], dtype=np.float64)
            if cell.size == 0:
                continue
            if cell.ndim == 1:
                cell = cell[None]
            if cell.shape[1] < 2:
                raise FormatError(
                    f"{path}: bouts{{{fly + 1},{b + 1}}} ({beh!r}) has no [start, end] columns"
                )
            for start, end in cell[:, :2].astype(np.int64):
                if start < 1 or end < start:
                    raise FormatError(
                        f"{path}: bouts{{{fly + 1},{b + 1}}} ({beh!r}) has bout [{start}, {end}]; "
                        "expected 1-based start <= end"
                    )
                if end > n_frames:
                    clipped += 1
                    end = n_frames
                f = np.arange(start - 1, end)
                frames.append(f)
                names.extend([beh] * len(f))
    if clipped:
        log.warning(
            "%s: %d bout(s) end after the track's last frame %d; clipped", path, clipped, n_frames
        )
    return behs, (np.concatenate(frames) if frames else np.zeros(0, np.int64)), names


# ------------------------------------------------------------------ import


def _split_of(path: Path, root: Path, default: str | None) -> str:
    rel = path.relative_to(root).parts[:-1] if path.is_relative_to(root) else path.parts[:-1]
    for part in reversed(rel):
        if part.lower() in _SPLIT_DIRS:
            return _SPLIT_DIRS[part.lower()]
    if default is None:
        raise FormatError(
            f"{path}: no train/test folder on its path below {root}; pass split= (--split train|test)"
        )
    return default


def _find_video(track_path: Path, movie: str) -> Path | None:
    folder = track_path.parent
    hit = video_stem_matches(folder, movie)
    if hit is not None:
        return hit
    candidates = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _VIDEO_EXT]
    return candidates[0] if len(candidates) == 1 else None


def _actions_for(track_path: Path, movie: str) -> Path | None:
    for sep in ("_", "-"):
        p = track_path.with_name(f"{movie}{sep}actions.mat")
        if p.is_file():
            return p
    return None


def import_flyvsfly(
    root: str | Path,
    out_dir: str | Path,
    split: str | None = None,
    skip_missing_videos: bool = False,
) -> Path:
    """Import a Fly vs. Fly (FlyTracker-format) folder tree into a project.

    Parameters
    ----------
    root
        Folder searched recursively for ``*_track.mat`` / ``*-track.mat`` files.
    out_dir
        The project folder to write.
    split
        Split of movies whose path names none (``train`` or ``test``).
    skip_missing_videos
        Leave out movies without a readable video (listed in the log) instead of failing.

    Returns
    -------
    Path
        The written ``project.yaml``.
    """
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise FormatError(f"{root}: Fly vs. Fly folder does not exist")
    tracks = sorted(p for p in root.rglob("*.mat") if _TRACK_RE.match(p.name))
    if not tracks:
        raise FormatError(f"{root}: no *_track.mat (FlyTracker) files found")
    taken: set[str] = set()
    videos: list[ImportedVideo] = []
    missing: list[str] = []
    all_behs: set[str] = set()
    n_agents = 1
    for tpath in tracks:
        movie = _TRACK_RE.match(tpath.name).group("movie")
        movie_split = _split_of(tpath, root, split)
        video = _find_video(tpath, movie)
        if video is None:
            missing.append(str(tpath.relative_to(root)))
            continue
        track = read_track(tpath)
        n_flies, n_frames = track.data.shape[:2]
        n_agents = max(n_agents, n_flies)
        rel = tpath.parent.relative_to(root).as_posix()
        vid = sanitize_video_id(movie if rel == "." else f"{rel}/{movie}", taken)
        apath = _actions_for(tpath, movie)
        labels = None
        if apath is None:
            log.warning("%s: no actions file; the movie has keypoints but no labels", tpath)
        else:
            behs, frames, names = read_actions(apath, n_flies, n_frames)
            all_behs.update(behs)
            labels = labels_table(vid, frames, names)
        videos.append(
            ImportedVideo(
                id=vid,
                path=video,
                split=movie_split,
                source=str(tpath.relative_to(root)),
                keypoints=track.pose().keypoints_table(vid),
                labels=labels,
            )
        )
    if missing:
        listing = ", ".join(missing[:20]) + (
            f", ... ({len(missing)} in all)" if len(missing) > 20 else ""
        )
        if not skip_missing_videos:
            raise FormatError(
                f"{len(missing)} Fly vs. Fly movie(s) have no readable video next to the track "
                f"file: {listing}; pass --skip-missing-videos to import the others"
            )
        log.warning("skipping %d movie(s) without a video: %s", len(missing), listing)
    if not videos:
        raise FormatError(f"{root}: no movie with a video")
    header = [
        "Fly vs. Fly (FlyTracker): agent n = row n of trk.data; keypoints "
        + ", ".join(k for k, _ in POINTS)
        + ".",
        f"Behaviours: {', '.join(sorted(all_behs)) or 'none'} (unlabelled frames are 'other').",
    ]
    return write_project(out_dir, videos, agents=n_agents, stages=PAPER_STAGES, header=header)


def run_import(args: argparse.Namespace) -> Path:
    """``bkind import flyvsfly`` (:data:`pipeline.formats.IMPORTS`): :func:`import_flyvsfly`."""
    return import_flyvsfly(args.src, args.out, args.split, args.skip_missing_videos)
