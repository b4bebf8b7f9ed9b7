"""The ``features`` stage function: read keypoints and tracks, compute, write one table."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.keypoints_gt import KeypointsGTError, read_keypoints_gt
from pipeline.stage import StageContext
from pipeline.store import ArtifactError
from pipeline.video import probe
from stages.features.compute import KeypointSeries, TrackSeries, compute_features, kp_label

log = logging.getLogger(__name__)


def video_frames(masks_path: Path) -> int:
    """Number of frames of a video, from the segment stage's masks (one row per frame).

    Only the ``frame`` column is read, so the label maps are not decoded. The frames must be
    0..T-1, each once.
    """
    if not masks_path.is_file():
        raise ArtifactError(f"{masks_path}: artifact does not exist")
    try:
        frames = pq.read_table(masks_path, columns=["frame"]).column("frame").to_numpy()
    except (pa.ArrowException, OSError, KeyError) as exc:
        raise ArtifactError(f"{masks_path}: cannot read column 'frame' ({exc})") from exc
    t_len = len(frames)
    if t_len == 0 or not np.array_equal(np.sort(frames), np.arange(t_len)):
        raise ArtifactError(f"{masks_path}: frames are not 0..{t_len - 1}, each once")
    return t_len


def _dense(
    frame: np.ndarray, agent_slot: np.ndarray, kp: np.ndarray, shape: tuple[int, ...], path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into a (T, N, K) array for long-format rows; errors name the bad row."""
    t_len, n_agents, n_kp = shape
    for name, values, hi in (("frame", frame, t_len), ("agent", agent_slot + 1, n_agents + 1)):
        lo = 0 if name == "frame" else 1
        bad = (values < lo) | (values >= hi)
        if bad.any():
            raise ArtifactError(
                f"{path}: column {name!r} has value {int(values[bad][0])} outside {lo}..{hi - 1} "
                f"(the video has {t_len} frames, the project {n_agents} agents)"
            )
    flat = (frame * n_agents + agent_slot) * n_kp + kp
    uniq, first, counts = np.unique(flat, return_index=True, return_counts=True)
    if (counts > 1).any():
        i = first[np.argmax(counts > 1)]
        raise ArtifactError(
            f"{path}: more than one row for frame {int(frame[i])}, agent {int(agent_slot[i]) + 1}, "
            f"keypoint {int(kp[i])}"
        )
    return flat, uniq


def heatmaps_series(table: pa.Table, n_frames: int, n_agents: int, path: Path) -> KeypointSeries:
    """Dense (T, N, K) arrays from a ``heatmaps`` table (every frame must be present).

    Agents are the slots 1..``n_agents``; a table whose only agent is 0 holds the whole-frame
    keypoints of the single-agent baseline (``masking: none``) and gives one agent ``a0``.
    """
    cols = {c: table.column(c).to_numpy() for c in ("frame", "agent", "keypoint")}
    agent_ids: tuple[int, ...] = tuple(range(1, n_agents + 1))
    if table.num_rows and cols["agent"].max() == 0:
        agent_ids, n_agents = (0,), 1
        cols["agent"] = cols["agent"] + 1
    n_kp = int(cols["keypoint"].max()) + 1 if table.num_rows else 0
    if n_kp == 0 or cols["keypoint"].min() < 0:
        raise ArtifactError(f"{path}: no keypoints (column 'keypoint' is empty or negative)")
    shape = (n_frames, n_agents, n_kp)
    flat, _ = _dense(
        cols["frame"].astype(np.int64),
        cols["agent"].astype(np.int64) - 1,
        cols["keypoint"].astype(np.int64),
        shape,
        path,
    )
    if len(flat) != n_frames * n_agents * n_kp:
        present = np.unique(cols["frame"])
        absent = np.setdiff1d(np.arange(n_frames), present)
        where = f"frame {int(absent[0])} has no rows" if len(absent) else "some rows are missing"
        raise ArtifactError(
            f"{path}: expected {n_frames * n_agents * n_kp} rows ({n_frames} frames x {n_agents} agents "
            f"x {n_kp} keypoints), got {len(flat)}; {where}"
        )
    arrays = {}
    for name in ("x", "y", "confidence", "var_x", "var_y", "cov_xy"):
        out = np.full(n_frames * n_agents * n_kp, np.nan)
        out[flat] = table.column(name).to_numpy(zero_copy_only=False)
        arrays[name] = out.reshape(shape)
    return KeypointSeries(**arrays, agents=agent_ids)


def _sorted_ids(values: list[Any]) -> list[Any]:
    """Agent ids in numeric order when all are integers (or integer strings), else text order."""
    try:
        return sorted(values, key=lambda v: int(str(v)))
    except ValueError:
        return sorted(values, key=str)


def gt_series(
    path: Path, video_id: str, n_agents: int, n_frames: int
) -> tuple[KeypointSeries, dict[str, Any]]:
    """Dense (T, N, K) arrays from a ``keypoints_gt`` table, and the id mapping used.

    Agents map to slots 1..N in sorted order, keypoint names to 0..K-1 in sorted order
    (see :mod:`stages.features`). Frames without a row are missing.
    """
    df = read_keypoints_gt(path, video_id)
    agent_ids = _sorted_ids(list(df["agent"].unique()))
    if len(agent_ids) != n_agents:
        raise KeypointsGTError(
            f"{path}: keypoints_gt of video {video_id!r} has {len(agent_ids)} agent(s) "
            f"({', '.join(map(str, agent_ids[:10]))}), but the project has agents: {n_agents}"
        )
    kp_names = sorted(str(k) for k in df["keypoint"].unique())
    slot = {a: i for i, a in enumerate(agent_ids)}
    kidx = {k: i for i, k in enumerate(kp_names)}
    shape = (n_frames, n_agents, len(kp_names))
    flat, _ = _dense(
        df["frame"].to_numpy(np.int64),
        df["agent"].map(slot).to_numpy(np.int64),
        df["keypoint"].astype(str).map(kidx).to_numpy(np.int64),
        shape,
        path,
    )
    arrays = {}
    for name in ("x", "y"):
        out = np.full(int(np.prod(shape)), np.nan)
        out[flat] = df[name].to_numpy(np.float64)
        arrays[name] = out.reshape(shape)
    mapping = {
        "agents": {f"a{i + 1}": str(a) for i, a in enumerate(agent_ids)},
        "keypoints": {kp_label(i, len(kp_names)): k for i, k in enumerate(kp_names)},
    }
    return KeypointSeries(**arrays), mapping


def tracks_series(table: pa.Table, n_frames: int, n_agents: int, path: Path) -> TrackSeries:
    """Dense (T, N) arrays from a segment ``tracks`` table; NaN where an agent has no row."""
    frame = table.column("frame").to_numpy().astype(np.int64)
    slot = table.column("agent").to_numpy().astype(np.int64) - 1
    flat, _ = _dense(frame, slot, np.zeros_like(frame), (n_frames, n_agents, 1), path)
    arrays = {}
    for name in ("cx", "cy", "area", "angle", "major", "minor"):
        out = np.full(n_frames * n_agents, np.nan)
        out[flat] = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        arrays[name] = out.reshape(n_frames, n_agents)
    return TrackSeries(**arrays)


def run(ctx: StageContext) -> None:
    """Compute the features of ``ctx.video`` and write them (one row per frame)."""
    cfg = ctx.config
    video = ctx.video
    n_agents = ctx.project.agents
    t0 = time.perf_counter()
    n_frames = video_frames(ctx.upstream_path("segment", "masks"))
    fps = video.fps if video.fps is not None else probe(video.source).fps
    if cfg.source == "gt":
        if video.keypoints_gt is None:
            raise KeypointsGTError(
                f"{ctx.project.path}: stages.features.source is 'gt', but video {video.id!r} has no keypoints_gt"
            )
        kp, mapping = gt_series(video.keypoints_gt, video.id, n_agents, n_frames)
        ctx.info["gt_mapping"] = mapping
        if cfg.include_confidence or cfg.include_covariance:
            log.warning(
                "%s: ground-truth keypoints have no confidence or covariance; those columns are left out",
                video.id,
            )
    else:
        kp = heatmaps_series(
            ctx.read_table("heatmaps"), n_frames, n_agents, ctx.upstream_path("heatmaps")
        )
    tracks = None
    if cfg.mask_features:
        tracks_path = ctx.upstream_path("segment", "tracks")
        tracks = tracks_series(ctx.read_table("segment", "tracks"), n_frames, n_agents, tracks_path)
    features = compute_features(kp, fps, cfg, tracks)
    table = pa.table(
        {
            "video_id": pa.array([video.id] * n_frames, pa.string()),
            "frame": pa.array(np.arange(n_frames, dtype=np.int32)),
            **{name: pa.array(values) for name, values in features.items()},
        }
    )
    ctx.write_table("", table)
    seconds = time.perf_counter() - t0
    ctx.info.update(
        {
            "frames": n_frames,
            "fps": fps,
            "features": len(features),
            "keypoints": kp.shape[2],
            "seconds": round(seconds, 3),
        }
    )
    log.info("%s: %d features x %d frames in %.2f s", video.id, len(features), n_frames, seconds)
