"""The pose every format reads into and writes from: :class:`Pose`, and tables to and from it.

A :class:`Pose` is a dense array of keypoints ``(n_frames, n_agents, n_keypoints, 2)`` with
names and optional per-point scores: what every reader of :mod:`pipeline.formats` returns and
every writer takes. :meth:`Pose.keypoints_table` gives the canonical keypoints_gt table
(:mod:`pipeline.keypoints_gt`) and :func:`pose_from_table` reads a long keypoints table
(keypoints_gt or heatmaps contract) back; :func:`export_likelihood` is the per-point score the
exports write. :class:`FormatError` is the error of a source that does not fit its format.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import BkindError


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
