"""Fixture writers for the pose formats, in the layouts the tools themselves publish."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest


def write_video(path: Path, n_frames: int = 6, size: tuple[int, int] = (64, 48)) -> Path:
    """A small MP4 with a moving bright square (a real, decodable video)."""
    import cv2

    w, h = size
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    assert writer.isOpened()
    for i in range(n_frames):
        img = np.full((h, w, 3), 40, np.uint8)
        img[10:20, 5 + 3 * i : 15 + 3 * i] = 220
        writer.write(img)
    writer.release()
    return path


def write_frame_folder(path: Path, n_frames: int = 5, size: tuple[int, int] = (64, 48)) -> Path:
    """A folder of grey PNG frames (lossless, for pixel checks)."""
    import cv2

    w, h = size
    path.mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        cv2.imwrite(str(path / f"{i:05d}.png"), np.full((h, w, 3), 128, np.uint8))
    return path


def write_sleap_analysis(path: Path, xy: np.ndarray, nodes, tracks, scores=None) -> Path:
    """An analysis HDF5 exactly as SLEAP's write_tracking_h5 writes it.

    ``xy`` is (frames, tracks, nodes, 2). SLEAP builds (frames, nodes, 2, tracks) and
    (tracks, frames) arrays and stores their transposes (column-major for MATLAB).
    """
    locations = xy.transpose(0, 2, 3, 1)  # frames, nodes, 2, tracks
    occupancy = np.isfinite(xy).any(axis=(2, 3)).T.astype(np.uint8)  # tracks, frames
    with h5py.File(path, "w") as f:
        f.create_dataset("track_names", data=[t.encode() for t in tracks])
        f.create_dataset("node_names", data=[n.encode() for n in nodes])
        f.create_dataset("tracks", data=np.transpose(locations))
        f.create_dataset("track_occupancy", data=np.transpose(occupancy))
        if scores is not None:
            f.create_dataset("point_scores", data=np.transpose(scores.transpose(0, 2, 1)))
    return path


def write_slp(path: Path, node_names, skeleton_order, instances, video="video.mp4") -> Path:
    """A .slp labels file in the published HDF5 layout (format 1.2), predicted instances only.

    ``instances`` is a list per frame of ``(track, points (n_nodes, 2), scores (n_nodes,))``;
    ``skeleton_order`` lists indices into ``node_names``: the skeleton's node order, in which
    each instance's points are stored.
    """
    frames, insts, points = [], [], []
    n_tracks = 1 + max(t for fr in instances for t, _, _ in fr)
    for fi, fr in enumerate(instances):
        start = len(insts)
        for t, pts, sc in fr:
            p0 = len(points)
            for (x, y), s in zip(pts, sc, strict=True):
                points.append((x, y, True, True, s))
            insts.append((len(insts), 1, fi, 0, t, -1, float(np.mean(sc)), p0, len(points), 0.0))
        frames.append((fi, 0, fi, start, len(insts)))
    md = {
        "version": "2.0.0",
        "nodes": [{"name": n, "weight": 1.0} for n in node_names],
        "skeletons": [
            {
                "directed": True,
                "graph": {"name": "fly", "num_edges_inserted": 0},
                "links": [],
                "multigraph": True,
                "nodes": [{"id": i} for i in skeleton_order],
            }
        ],
        "videos": [],
        "tracks": [],
        "suggestions": [],
        "negative_anchors": {},
        "provenance": {},
    }
    with h5py.File(path, "w") as f:
        g = f.create_group("metadata")
        g.attrs["format_id"] = 1.2
        g.attrs["json"] = np.bytes_(json.dumps(md))
        f.create_dataset(
            "frames",
            data=np.array(
                frames,
                dtype=[
                    ("frame_id", "<u8"),
                    ("video", "<u4"),
                    ("frame_idx", "<u8"),
                    ("instance_id_start", "<u8"),
                    ("instance_id_end", "<u8"),
                ],
            ),
        )
        f.create_dataset(
            "instances",
            data=np.array(
                insts,
                dtype=[
                    ("instance_id", "<i8"),
                    ("instance_type", "u1"),
                    ("frame_id", "<u8"),
                    ("skeleton", "<u4"),
                    ("track", "<i4"),
                    ("from_predicted", "<i8"),
                    ("score", "<f4"),
                    ("point_id_start", "<u8"),
                    ("point_id_end", "<u8"),
                    ("tracking_score", "<f4"),
                ],
            ),
        )
        f.create_dataset(
            "points",
            data=np.zeros(
                0, dtype=[("x", "<f8"), ("y", "<f8"), ("visible", "?"), ("complete", "?")]
            ),
        )
        f.create_dataset(
            "pred_points",
            data=np.array(
                points,
                dtype=[
                    ("x", "<f8"),
                    ("y", "<f8"),
                    ("visible", "?"),
                    ("complete", "?"),
                    ("score", "<f8"),
                ],
            ),
        )
        f.create_dataset(
            "tracks_json", data=[json.dumps([0, str(t + 1)]).encode() for t in range(n_tracks)]
        )
        f.create_dataset(
            "videos_json", data=[json.dumps({"backend": {"filename": video}}).encode()]
        )
        f.create_dataset("suggestions_json", data=np.zeros(0))
    return path


@pytest.fixture
def mp4(tmp_path):
    # As long (7 frames) and as large as the pose fixtures (coordinates up to 100 px): imports
    # check keypoints against their video.
    return write_video(tmp_path / "videos" / "clip.mp4", 7, size=(128, 112))


def write_mat73(path: Path, variables: dict) -> Path:
    """A MATLAB -v7.3 file (HDF5) as MATLAB lays it out.

    Arrays are stored transposed (column-major), char arrays as uint16 code units, cell arrays
    as object references into ``#refs#``, empty arrays as a ``[0, 0]`` uint64 placeholder with
    ``MATLAB_empty``, structs as groups. Values: dict (struct), str (char), object ndarray
    (cell), numeric ndarray.
    """
    counter = iter(range(1_000_000))

    def put(parent, name, value):
        if isinstance(value, dict):
            g = parent.create_group(name)
            g.attrs["MATLAB_class"] = np.bytes_("struct")
            for k, v in value.items():
                put(g, k, v)
            return g
        if isinstance(value, str):
            ds = parent.create_dataset(name, data=np.array([[ord(c)] for c in value], np.uint16))
            ds.attrs["MATLAB_class"] = np.bytes_("char")
            ds.attrs["MATLAB_int_decode"] = np.int32(2)
            return ds
        value = np.asarray(value)
        if value.dtype == object:
            refs = np.empty(value.shape[::-1], dtype=h5py.ref_dtype)
            for idx in np.ndindex(value.shape):
                refs[idx[::-1]] = put(f["#refs#"], f"r{next(counter)}", value[idx]).ref
            ds = parent.create_dataset(name, data=refs)
            ds.attrs["MATLAB_class"] = np.bytes_("cell")
            return ds
        if value.size == 0:
            ds = parent.create_dataset(name, data=np.zeros(2, np.uint64))
            ds.attrs["MATLAB_class"] = np.bytes_("double")
            ds.attrs["MATLAB_empty"] = np.uint8(1)
            return ds
        ds = parent.create_dataset(name, data=np.asarray(value, np.float64).T)
        ds.attrs["MATLAB_class"] = np.bytes_("double")
        return ds

    with h5py.File(path, "w", userblock_size=512) as f:
        f.create_group("#refs#")
        for k, v in variables.items():
            put(f, k, v)
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, written by the bkind-multi tests".ljust(116))
    return path


def cell(items, shape=None) -> np.ndarray:
    """An object array (MATLAB cell array) of the given items and shape (default 1 x n)."""
    items = list(items)
    out = np.empty(len(items), dtype=object)
    for i, v in enumerate(items):
        out[i] = v
    return out.reshape(shape or (1, len(items)))


class AgentClip:
    """Two (or more) bright ellipses circling on a dark floor, with body points that follow them.

    Agent ``i`` orbits the frame centre on its own radius, speed and direction, its long axis
    along the direction of motion (the heading), so a background-subtraction segmenter finds
    one blob per agent and keypoints regressed from the masks are meaningful. Agents keep
    apart: the orbits differ by more than the sum of the half-widths.

    Parameters
    ----------
    n_frames
        Length of the clip.
    size
        ``(width, height)`` in pixels.
    agents
        Number of agents (one orbit each).
    seed
        Seed of the small jitter on positions and headings.
    """

    def __init__(
        self, n_frames: int, size: tuple[int, int] = (128, 96), agents: int = 2, seed: int = 0
    ) -> None:
        rng = np.random.default_rng(seed)
        w, h = size
        t = np.arange(n_frames)[:, None]
        radius = min(w, h) * np.linspace(0.36, 0.16, agents)[None]
        # rad per frame: periods of 40 and 30 frames, neighbours circling opposite ways
        i = np.arange(agents)
        speed = (2 * np.pi / (40 - 10 * (i % 2)) * (-1.0) ** i)[None]
        phase = rng.uniform(0, 2 * np.pi, agents)[None]
        theta = phase + speed * t
        self.size = size
        self.centers = np.stack(
            [w / 2 + radius * np.cos(theta), h / 2 + radius * np.sin(theta)], -1
        ) + rng.normal(0, 0.3, (n_frames, agents, 2))
        # the tangent of the orbit: the direction of motion
        self.angles = theta + np.sign(speed) * np.pi / 2 + rng.normal(0, 0.05, theta.shape)
        self.axes = np.tile([min(w, h) * 0.1, min(w, h) * 0.045], (agents, 1))  # semi-axes
        self.brightness = np.linspace(255, 190, agents).round().astype(int)

    def points(self, offsets: np.ndarray) -> np.ndarray:
        """``(frames, agents, P, 2)`` image points at body-frame ``offsets`` ``(P, 2)``.

        Offsets are in units of the semi-axes: ``(1, 0)`` is the front tip of the long axis,
        ``(0, 1)`` the right side (image y points down).
        """
        o = np.asarray(offsets, np.float64)[None, None] * self.axes[None, :, None]
        c, s = np.cos(self.angles)[..., None], np.sin(self.angles)[..., None]
        x = self.centers[..., None, 0] + c * o[..., 0] - s * o[..., 1]
        y = self.centers[..., None, 1] + s * o[..., 0] + c * o[..., 1]
        return np.stack([x, y], -1)

    def write(self, path: Path, fps: float = 30.0) -> Path:
        """Render the clip as an MP4-coded video (any container OpenCV writes: .mp4, .avi)."""
        import cv2

        w, h = self.size
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        assert writer.isOpened()
        for f in range(len(self.centers)):
            img = np.full((h, w, 3), 25, np.uint8)
            for a in range(self.centers.shape[1]):
                cv2.ellipse(
                    img,
                    (self.centers[f, a] * 16).round().astype(int).tolist(),
                    (self.axes[a] * 16).round().astype(int).tolist(),
                    float(np.degrees(self.angles[f, a])),
                    0,
                    360,
                    (int(self.brightness[a]),) * 3,
                    -1,
                    cv2.LINE_AA,
                    shift=4,
                )
            writer.write(img)
        writer.release()
        return path


# ------------------------------------------------------------------ CalMS21 task 1

CALMS21_VOCAB = {"attack": 0, "investigation": 1, "mount": 2, "other": 3}


def calms21_sequence(keypoints: np.ndarray, scores: np.ndarray, annotations) -> dict:
    """One sequence entry of a task-1 JSON from ``(T, mouse, keypoint, xy)`` points."""
    return {
        "keypoints": np.asarray(keypoints).transpose(0, 1, 3, 2).round(2).tolist(),
        "scores": np.asarray(scores).round(3).tolist(),
        "annotations": [int(a) for a in annotations],
        "metadata": {"annotator-id": 0, "vocab": dict(CALMS21_VOCAB)},
    }


def write_calms21_release(root: Path, splits: dict[str, dict[str, dict]], video) -> Path:
    """The CalMS21 task-1 release under ``root``: the JSON files and ``task1_videos_mp4/``.

    ``splits`` maps ``train``/``test`` to ``{sequence name: sequence}``; ``video(path, split,
    name)`` writes the video of each sequence at the release's path for it.
    """
    root.mkdir(parents=True, exist_ok=True)
    for split, seqs in splits.items():
        (root / f"calms21_task1_{split}.json").write_text(json.dumps({"annotator-id_0": seqs}))
        for name in seqs:
            video(root / "task1_videos_mp4" / split / f"{name.split('/')[-1]}.mp4", split, name)
    return root


# ------------------------------------------------------------------ FlyTracker

FLYTRACKER_NAMES = [
    "pos x",
    "pos y",
    "ori",
    "major axis len",
    "minor axis len",
    "body area",
    "fg area",
    "img contrast",
    "min fg dist",
    "wing l x",
    "wing l y",
    "wing r x",
    "wing r y",
    "wing l ang",
    "wing l len",
    "wing r ang",
    "wing r len",
    *[f"leg {i} {c}" for i in range(1, 7) for c in "xy"],
    *[f"leg {i} ang" for i in range(1, 7)],
]
"""FlyTracker's ``trk.names``."""


def write_flytracker_movie(
    folder: Path,
    movie: str,
    data: np.ndarray,
    behs: list[str] | None,
    bouts: np.ndarray | None,
    v73: bool = False,
) -> tuple[Path, Path | None]:
    """``<movie>_track.mat`` (``trk.names``, ``trk.data``) and ``<movie>_actions.mat``.

    ``data`` is ``[n_flies, n_frames, n_fields]`` over :data:`FLYTRACKER_NAMES`; ``bouts`` the
    ``{n_flies, n_behs}`` cell array of ``[start, end, flag]`` rows (1-based, inclusive). With
    ``behs=None`` no actions file is written. ``v73`` writes MATLAB -v7.3 (HDF5) files, else v5.
    """
    import scipy.io

    save = write_mat73 if v73 else scipy.io.savemat
    folder.mkdir(parents=True, exist_ok=True)
    track = folder / f"{movie}_track.mat"
    save(track, {"trk": {"names": cell(FLYTRACKER_NAMES), "data": data}})
    if behs is None:
        return track, None
    actions = folder / f"{movie}_actions.mat"
    save(actions, {"behs": cell(behs), "bouts": bouts})
    return track, actions
