"""SLEAP: ``.slp`` labels files (through sleap-io) and analysis HDF5 files (through h5py).

**Analysis HDF5** (``sleap-convert --format analysis``, SLEAP's File > Export Analysis) is a
small, documented set of dense arrays, read and written here with h5py. As SLEAP writes it
(``sleap/info/write_tracking_h5.py``: arrays built row-major and transposed for MATLAB), h5py
sees::

    tracks           (n_tracks, 2, n_nodes, n_frames)   float64, NaN where missing
    track_occupancy  (n_frames, n_tracks)               uint8   (not transposed like the rest)
    point_scores     (n_tracks, n_nodes, n_frames)      float64 (optional)
    instance_scores  (n_tracks, n_frames)               float64 (optional)
    tracking_scores  (n_tracks, n_frames)               float64 (optional)
    node_names       (n_nodes,)  bytes;  track_names (n_tracks,) bytes
    edge_names (n_edges, 2) bytes, edge_inds (n_edges, 2) int; labels_path, video_path (str),
    video_ind (int), provenance (JSON str)

This was checked on a file SLEAP wrote (2 tracks, 13 nodes, 3000 frames: ``tracks`` is
(2, 2, 13, 3000), ``track_occupancy`` (3000, 2)). Files written by sleap-io with another axis
order carry a ``dims`` attribute on ``tracks``, which the reader follows. Frame axis index =
video frame index (SLEAP exports all frames from 0).

**.slp** files are SLEAP's own, evolving HDF5 schema; they are read with
`sleap-io <https://github.com/talmolab/sleap-io>`_, an optional extra
(``pip install 'bkind-multi[sleap]'``). User-labelled instances are preferred over predicted
ones of the same track, as SLEAP's exports do.

**Which tracks become agents.** A tracker leaves short fragment tracks beside the animals' real
identities (in the SLEAP fly sample, tracks 0 and 1 cover all 1100 frames and 25 more tracks
hold 1-15 instances each, extra detections of the same two flies). The importer keeps the
``agents`` tracks with the most occupied frames, in their file order, and drops the others
(counted in the log). Without ``agents``, the kept tracks are those occupied in at least half
of the frames that have any instance (at least one track).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import MissingDependencyError
from pipeline.formats.importing import import_pose, pose_split, require_file, unique_names
from pipeline.formats.pose import FormatError, Pose
from pipeline.store import atomic_path

if TYPE_CHECKING:
    import argparse

log = logging.getLogger(__name__)

SLEAP_IO_MISSING = (
    "reading .slp files needs sleap-io: pip install 'bkind-multi[sleap]' (or pip install sleap-io); "
    "or export an analysis HDF5 from SLEAP (File > Export Analysis HDF5) and import that"
)
_MATLAB_DIMS = ("track", "xy", "node", "frame")


def _strings(ds) -> list[str]:
    return [s.decode() if isinstance(s, bytes) else str(s) for s in np.asarray(ds[()]).ravel()]


def read_analysis_h5(path: str | Path) -> Pose:
    """Read a SLEAP analysis HDF5 file (layout in the module docstring).

    Returns
    -------
    Pose
        All tracks of the file as agents (``track_names`` as agent names), ``point_scores`` as
        scores when present.
    """
    import h5py

    path = require_file(path, "SLEAP analysis file")
    if not h5py.is_hdf5(path):
        raise FormatError(f"{path}: not an HDF5 file")
    with h5py.File(path, "r") as f:
        for key in ("tracks", "node_names"):
            if key not in f:
                raise FormatError(
                    f"{path}: missing dataset {key!r}; not a SLEAP analysis file "
                    f"(datasets: {', '.join(f.keys())})"
                )
        nodes = unique_names(_strings(f["node_names"]), "node name", path)
        raw = np.asarray(f["tracks"][()], dtype=np.float64)
        dims = f["tracks"].attrs.get("dims")
        dims = tuple(json.loads(dims)) if dims is not None else _MATLAB_DIMS
        if sorted(dims) != sorted(_MATLAB_DIMS) or raw.ndim != 4:
            raise FormatError(f"{path}: dataset 'tracks' has shape {raw.shape} and dims {dims}")
        order = [dims.index(d) for d in ("frame", "track", "node", "xy")]
        xy = raw.transpose(order)  # (frames, tracks, nodes, 2)
        n_frames, n_tracks, n_nodes, n_xy = xy.shape
        if n_nodes != len(nodes) or n_xy != 2:
            raise FormatError(
                f"{path}: dataset 'tracks' has shape {raw.shape} (dims {dims}), which does not "
                f"match {len(nodes)} node_names and 2 coordinates"
            )
        names = _strings(f["track_names"]) if "track_names" in f else []
        if len(names) != n_tracks:
            names = [f"track_{i}" for i in range(n_tracks)]
        scores = None
        if "point_scores" in f:
            ps = np.asarray(f["point_scores"][()], dtype=np.float64)
            sdims = [d for d in dims if d != "xy"]
            scores = ps.transpose([sdims.index(d) for d in ("frame", "track", "node")])
            if scores.shape != xy.shape[:3]:
                raise FormatError(f"{path}: point_scores has shape {ps.shape}, tracks {raw.shape}")
        if "track_occupancy" in f:
            occ = np.asarray(f["track_occupancy"][()])
            if occ.shape == (n_tracks, n_frames) and n_tracks != n_frames:
                occ = occ.T
            if occ.shape != (n_frames, n_tracks):
                raise FormatError(
                    f"{path}: track_occupancy has shape {occ.shape}, expected ({n_frames}, {n_tracks})"
                )
            # An unoccupied slot has no instance: drop stray coordinates there.
            xy = np.where(occ.astype(bool)[:, :, None, None], xy, np.nan)
    return Pose(xy, nodes, names, None, scores)


def read_slp(path: str | Path) -> Pose:
    """Read a SLEAP ``.slp`` labels file with sleap-io (first video, tracked instances).

    Raises
    ------
    ImportError
        With install instructions when sleap-io is not installed.
    """
    path = require_file(path, "SLEAP labels file")
    try:
        import sleap_io as sio
    except ImportError as exc:
        raise MissingDependencyError(SLEAP_IO_MISSING) from exc
    try:
        labels = sio.load_slp(str(path), open_videos=False)
    except (OSError, KeyError, ValueError) as exc:
        raise FormatError(f"{path}: not a readable SLEAP .slp file ({exc})") from exc
    if not labels.skeletons or not labels.videos:
        raise FormatError(f"{path}: no skeleton or no video in the labels file")
    if len(labels.videos) > 1:
        log.warning(
            "%s: %d videos; importing the first (%s)",
            path,
            len(labels.videos),
            labels.videos[0].filename,
        )
    nodes = unique_names(labels.skeletons[-1].node_names, "node name", path)
    if labels.tracks:
        arr = labels.numpy(video=0, untracked=False, return_confidence=True, user_instances=True)
        names = [t.name for t in labels.tracks]
        untracked = sum(
            1
            for lf in labels.labeled_frames
            if lf.video is labels.videos[0]
            for i in lf.instances
            if i.track is None
        )
        if untracked:
            log.warning("%s: %d instance(s) without a track ignored", path, untracked)
    else:
        arr = labels.numpy(video=0, untracked=True, return_confidence=True, user_instances=True)
        names = [f"instance_{i}" for i in range(arr.shape[1])]
        if arr.shape[1] > 1:
            raise FormatError(
                f"{path}: instances carry no tracks and frames hold up to {arr.shape[1]} animals; "
                "identities are unknown. Track the predictions in SLEAP first"
            )
    xy = arr[..., :2].astype(np.float64)
    scores = arr[..., 2].astype(np.float64)
    return Pose(xy, nodes, names, None, scores)


def read_sleap(path: str | Path) -> Pose:
    """Read a ``.slp`` (sleap-io) or analysis ``.h5`` file, chosen by content."""
    import h5py

    path = require_file(path, "SLEAP file")
    if not h5py.is_hdf5(path):
        raise FormatError(f"{path}: not an HDF5 file, so neither a SLEAP .slp nor an analysis file")
    with h5py.File(path, "r") as f:
        is_analysis = "tracks" in f and "node_names" in f
        is_slp = "metadata" in f and "frames" in f
    if is_analysis:
        return read_analysis_h5(path)
    if is_slp:
        return read_slp(path)
    raise FormatError(f"{path}: HDF5 file is neither a SLEAP analysis file nor a .slp labels file")


def select_tracks(pose: Pose, agents: int | None = None, where: str = "") -> Pose:
    """Keep the tracks that are the animals' identities (rule in the module docstring)."""
    occupied = np.isfinite(pose.xy).any(axis=(2, 3))  # (frames, tracks)
    counts = occupied.sum(axis=0)
    if agents is None:
        any_frames = max(int(occupied.any(axis=1).sum()), 1)
        agents = max(int((counts >= 0.5 * any_frames).sum()), 1)
    if agents > pose.n_agents:
        raise FormatError(
            f"{where}: {agents} agents asked for, the file has {pose.n_agents} track(s)"
        )
    keep = np.sort(np.argsort(-counts, kind="stable")[:agents])
    dropped = np.setdiff1d(np.arange(pose.n_agents), keep)
    if dropped.size:
        log.info(
            "%s: keeping tracks %s as agents 1..%d; dropping %d fragment track(s) with %d instance(s)",
            where,
            ", ".join(pose.agent_names[i] for i in keep),
            agents,
            dropped.size,
            int(counts[dropped].sum()),
        )
    return Pose(
        pose.xy[:, keep],
        list(pose.keypoint_names),
        [pose.agent_names[i] for i in keep],
        pose.frames,
        None if pose.scores is None else pose.scores[:, keep],
    )


def write_analysis_h5(
    path: str | Path, pose: Pose, video_path: str = "", labels_path: str = ""
) -> Path:
    """Write ``pose`` as a SLEAP analysis HDF5 file, in the layout SLEAP itself writes.

    Frames are spread to ``0..max(frame)``; ``track_occupancy`` is 1 where an agent has any
    finite point; ``point_scores`` are the pose's scores (NaN without them);
    ``instance_scores`` their mean over keypoints; ``tracking_scores`` NaN (no tracker score).
    The file is written atomically.
    """
    import h5py

    pose = pose.dense_frames()
    occupancy = np.isfinite(pose.xy).any(axis=(2, 3)).astype(np.uint8)  # (frames, tracks)
    scores = pose.scores if pose.scores is not None else np.full(pose.xy.shape[:3], np.nan)
    finite = np.isfinite(scores)
    n_scored = finite.sum(axis=2)
    # Mean over the scored keypoints; NaN for an instance with no score (or no instance).
    inst = np.where(finite, scores, 0.0).sum(axis=2) / np.maximum(n_scored, 1)
    inst = np.where((occupancy > 0) & (n_scored > 0), inst, np.nan)
    data = {
        # (frames, tracks, nodes, 2) -> (tracks, 2, nodes, frames)
        "tracks": pose.xy.transpose(1, 3, 2, 0),
        "track_occupancy": occupancy,
        "point_scores": scores.transpose(1, 2, 0),
        "instance_scores": inst.T,
        "tracking_scores": np.full((pose.n_agents, pose.n_frames), np.nan),
    }
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(
                "track_names", data=np.array([n.encode() for n in pose.agent_names], dtype="S")
            )
            f.create_dataset(
                "node_names", data=np.array([n.encode() for n in pose.keypoint_names], dtype="S")
            )
            f.create_dataset("edge_names", data=np.zeros((0, 2), dtype="S1"))
            f.create_dataset("edge_inds", data=np.zeros((0, 2), dtype=np.int64))
            for key, val in data.items():
                f.create_dataset(key, data=val, compression="gzip", compression_opts=4)
            f.create_dataset("labels_path", data=str(labels_path))
            f.create_dataset("video_path", data=str(video_path))
            f.create_dataset("video_ind", data=0)
            f.create_dataset("provenance", data=json.dumps({"software": "bkind-multi"}))
    return Path(path)


def import_sleap(
    src: str | Path,
    video: str | Path,
    out_dir: str | Path,
    video_id: str | None = None,
    split: str = "train",
    agents: int | None = None,
    stages: dict | None = None,
    test_fraction: float | None = None,
) -> Path:
    """Import a SLEAP file's keypoints as the ground truth of one video of a project.

    Parameters
    ----------
    src
        ``.slp`` or analysis ``.h5`` file.
    video
        The video (or frame folder) the keypoints belong to.
    out_dir
        Project folder (created, or merged into when it has a ``project.yaml``).
    video_id
        Id of the video (default: the sanitised video file stem).
    split
        ``train`` or ``test``.
    agents
        Number of tracks to keep (default: see the module docstring).
    stages
        Stage settings for a new project.
    test_fraction
        Cut the video into a train and a test part (see
        :func:`pipeline.formats.importing.import_pose`).

    Returns
    -------
    Path
        The ``project.yaml``.
    """
    src = require_file(src, "SLEAP file")
    pose = select_tracks(read_sleap(src), agents, str(src))
    return import_pose(
        pose, src, video, out_dir, video_id, split, stages, "SLEAP", test_fraction=test_fraction
    )


def run_import(args: argparse.Namespace) -> Path:
    """``bkind import sleap`` (:data:`pipeline.formats.IMPORTS`): :func:`import_sleap`."""
    return import_sleap(
        args.src,
        args.video,
        args.out,
        args.video_id,
        pose_split(args),
        args.agents,
        test_fraction=args.test_fraction,
    )
