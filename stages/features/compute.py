"""Vectorised computation of the generic features (names in :mod:`stages.features`).

Everything works on whole arrays of shape (T, N, K) (frames, agents, keypoints): a few
thousand frames take milliseconds, not seconds. Missing values are NaN throughout; a feature
that depends on a missing value is NaN, never a guess.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.features import FeaturesConfig


@dataclass
class KeypointSeries:
    """Keypoints of one video as dense arrays of shape (T, N, K); NaN where missing.

    ``confidence`` and the covariance arrays are ``None`` when the source has none
    (ground truth). ``agents`` are the ids along axis N: slots 1..N by default, or ``(0,)``
    for the whole-frame keypoints of the single-agent baseline (``masking: none``).
    """

    x: np.ndarray
    y: np.ndarray
    confidence: np.ndarray | None = None
    var_x: np.ndarray | None = None
    var_y: np.ndarray | None = None
    cov_xy: np.ndarray | None = None
    agents: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.x.ndim != 3 or self.x.shape != self.y.shape:
            raise ValueError(
                f"keypoint arrays must have the same shape (T, N, K), got {self.x.shape} and {self.y.shape}"
            )
        for name in ("confidence", "var_x", "var_y", "cov_xy"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != self.x.shape:
                raise ValueError(f"{name}: shape {arr.shape}, expected {self.x.shape}")
        if self.agents is None:
            self.agents = tuple(range(1, self.x.shape[1] + 1))
        if len(self.agents) != self.x.shape[1]:
            raise ValueError(f"agents: {len(self.agents)} ids for {self.x.shape[1]} agents")

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.x.shape  # type: ignore[return-value]


@dataclass
class TrackSeries:
    """Mask tracks of one video as arrays of shape (T, N); NaN where the agent has no mask.

    ``angle`` is the orientation of the mask ellipse's major axis in radians.
    """

    cx: np.ndarray
    cy: np.ndarray
    area: np.ndarray
    angle: np.ndarray
    major: np.ndarray
    minor: np.ndarray


@dataclass
class GapPlan:
    """Where and how a (T, S) series with gaps gets linearly interpolated."""

    fill: np.ndarray  # (T, S) bool: interpolated entries
    prev: np.ndarray  # (T, S) index of the previous observed frame (clipped into range)
    next: np.ndarray  # (T, S) index of the next observed frame (clipped into range)
    weight: np.ndarray  # (T, S) position between prev and next, 0..1
    missing: np.ndarray  # (T, S) bool: still missing after interpolation
    cols: np.ndarray = field(repr=False)  # (T, S) column index, for gathering


def plan_gaps(missing: np.ndarray, max_gap: int) -> GapPlan:
    """Plan the interpolation of the gaps of a (T, S) series.

    A run of missing frames is filled when it has an observed frame on both sides and is
    at most ``max_gap`` frames long; runs at the start or the end of the video cannot be
    interpolated and stay missing, like longer runs.
    """
    t_len = missing.shape[0]
    idx = np.arange(t_len)[:, None]
    prev = np.maximum.accumulate(np.where(missing, -1, idx), axis=0)
    nxt = np.minimum.accumulate(np.where(missing, t_len, idx)[::-1], axis=0)[::-1]
    fill = missing & (prev >= 0) & (nxt < t_len) & (nxt - prev - 1 <= max_gap)
    weight = (idx - prev) / np.maximum(nxt - prev, 1)
    cols = np.broadcast_to(np.arange(missing.shape[1]), missing.shape)
    return GapPlan(
        fill=fill,
        prev=np.clip(prev, 0, t_len - 1),
        next=np.clip(nxt, 0, t_len - 1),
        weight=weight,
        missing=missing & ~fill,
        cols=cols,
    )


def apply_gaps(values: np.ndarray, plan: GapPlan) -> np.ndarray:
    """Fill ``values`` (T, S) where ``plan`` says so (a new array)."""
    v0 = values[plan.prev, plan.cols]
    v1 = values[plan.next, plan.cols]
    out = values.copy()
    out[plan.fill] = (v0 + (v1 - v0) * plan.weight)[plan.fill]
    return out


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average along axis 0 over the observed values of each window.

    Windows are shortened at the ends of the video; a missing value stays missing (the
    average never invents a position inside a gap).
    """
    if window <= 1:
        return values
    t_len = values.shape[0]
    flat = values.reshape(t_len, -1)
    valid = ~np.isnan(flat)
    zero = np.zeros((1, flat.shape[1]))
    csum = np.concatenate([zero, np.cumsum(np.where(valid, flat, 0.0), axis=0)])
    ccnt = np.concatenate([zero, np.cumsum(valid, axis=0)])
    half = window // 2
    lo = np.clip(np.arange(t_len) - half, 0, t_len)
    hi = np.clip(np.arange(t_len) + half + 1, 0, t_len)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (csum[hi] - csum[lo]) / (ccnt[hi] - ccnt[lo])
    out[~valid] = np.nan
    return out.reshape(values.shape)


def derivative(values: np.ndarray, fps: float) -> np.ndarray:
    """Time derivative along axis 0 in units per second (central differences).

    Second-order one-sided differences at the ends, so a quadratic trajectory has its exact
    derivative in every frame. A frame next to a missing one gets NaN.
    """
    t_len = values.shape[0]
    if t_len < 2:
        return np.full_like(values, np.nan)
    return np.gradient(values, axis=0, edge_order=2 if t_len >= 3 else 1) * fps


def body_axis(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    """Keypoint centroid and oriented first principal axis of each agent.

    Parameters
    ----------
    x, y
        (T, N, K) keypoint coordinates, NaN where missing.

    Returns
    -------
    cx, cy, ux, uy
        (T, N) centroid and unit axis vector; NaN where fewer than two keypoints are known.
        The axis is flipped to agree with the previous frame's and then, per run of frames
        without a gap, to point towards keypoint 0 on average (see :mod:`stages.features`).
    """
    valid = ~(np.isnan(x) | np.isnan(y))
    count = valid.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.where(valid, x, 0.0).sum(-1) / count
        cy = np.where(valid, y, 0.0).sum(-1) / count
        dx = np.where(valid, x - cx[..., None], 0.0)
        dy = np.where(valid, y - cy[..., None], 0.0)
        sxx = (dx * dx).sum(-1)
        syy = (dy * dy).sum(-1)
        sxy = (dx * dy).sum(-1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    theta[count < 2] = np.nan
    ux, uy = np.cos(theta), np.sin(theta)
    # Temporal consistency: flip where the axis turned by more than 90 degrees in one frame,
    # which at video frame rates means the eigenvector's sign flipped, not the animal.
    step = np.ones_like(ux)
    with np.errstate(invalid="ignore"):
        step[1:] = np.where(ux[1:] * ux[:-1] + uy[1:] * uy[:-1] < 0, -1.0, 1.0)
    sign = np.cumprod(step, axis=0)
    ux, uy = ux * sign, uy * sign
    # Per run without a gap, point to the end where keypoint 0 is.
    t_len, n_agents = ux.shape
    gap = np.isnan(ux)
    run_id = np.cumsum(gap, axis=0) + np.arange(n_agents) * (t_len + 1)
    score = np.nan_to_num((x[..., 0] - cx) * ux + (y[..., 0] - cy) * uy)
    totals = np.bincount(run_id.ravel(), weights=score.ravel(), minlength=n_agents * (t_len + 1))
    orient = np.where(totals[run_id] < 0, -1.0, 1.0)
    return cx, cy, ux * orient, uy * orient


def _unit(dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of the direction of (dx, dy); NaN for a zero or missing vector."""
    d = np.hypot(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(d > 0, d, np.nan)
        return dy / d, dx / d


def _rotate(sin_a, cos_a, sin_b, cos_b) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of the angle a - b."""
    return sin_a * cos_b - cos_a * sin_b, cos_a * cos_b + sin_a * sin_b


def kp_label(k: int, n_keypoints: int) -> str:
    """``kp03``: keypoint index, zero-padded to the width the keypoint count needs (>= 2)."""
    return f"kp{k:0{max(2, len(str(n_keypoints - 1)))}d}"


class _Columns:
    """Ordered feature columns: blocks of (T, c) arrays plus their names."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.blocks: list[np.ndarray] = []

    def add(self, names: list[str], block: np.ndarray) -> None:
        block = block.reshape(block.shape[0], -1)
        if block.shape[1] != len(names):
            raise AssertionError(f"{len(names)} names for {block.shape[1]} columns")
        self.names.extend(names)
        self.blocks.append(block.astype(np.float32))

    def result(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for block, start in zip(
            self.blocks, np.cumsum([0] + [b.shape[1] for b in self.blocks]), strict=False
        ):
            cols = np.ascontiguousarray(block.T)
            for j in range(cols.shape[0]):
                out[self.names[start + j]] = cols[j]
        if len(out) != len(self.names):
            raise AssertionError("duplicate feature names")
        return out


def compute_features(
    kp: KeypointSeries,
    fps: float,
    config: FeaturesConfig,
    tracks: TrackSeries | None = None,
) -> dict[str, np.ndarray]:
    """All features of one video.

    Parameters
    ----------
    kp
        Keypoints (T, N, K) in pixels; NaN where missing.
    fps
        Frames per second (speeds are in pixels/s, accelerations in pixels/s^2).
    config
        Which features, smoothing and gap length.
    tracks
        Mask tracks (T, N) for the mask features, or ``None``.

    Returns
    -------
    dict
        Feature name -> ``float32`` array of length T, in a fixed order.
    """
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    t_len, n_agents, n_kp = kp.shape
    agents = [f"a{a}" for a in kp.agents]
    kps = [kp_label(k, n_kp) for k in range(n_kp)]
    per_kp = [f"{a}_{k}" for a in agents for k in kps]

    missing = np.isnan(kp.x) | np.isnan(kp.y)
    plan = plan_gaps(missing.reshape(t_len, -1), config.max_gap)

    def filled(arr: np.ndarray) -> np.ndarray:
        arr = np.where(missing, np.nan, arr.astype(np.float64))
        return apply_gaps(arr.reshape(t_len, -1), plan).reshape(t_len, n_agents, n_kp)

    x = smooth(filled(kp.x), config.smoothing)
    y = smooth(filled(kp.y), config.smoothing)
    cols = _Columns()

    if config.positions:
        cols.add([f"{p}_x" for p in per_kp], x)
        cols.add([f"{p}_y" for p in per_kp], y)
    if config.include_confidence and kp.confidence is not None:
        cols.add([f"{p}_conf" for p in per_kp], filled(kp.confidence))
    if config.include_covariance and kp.var_x is not None:
        for name in ("var_x", "var_y", "cov_xy"):
            cols.add([f"{p}_{name}" for p in per_kp], filled(getattr(kp, name)))
    if config.speed:
        vx, vy = derivative(x, fps), derivative(y, fps)
        cols.add([f"{p}_speed" for p in per_kp], np.hypot(vx, vy))
        cols.add([f"{p}_accel" for p in per_kp], np.hypot(derivative(vx, fps), derivative(vy, fps)))
    if config.distances:
        px, py = x.reshape(t_len, -1), y.reshape(t_len, -1)
        i, j = np.triu_indices(n_agents * n_kp, 1)
        names = [
            f"dist_{per_kp[a].replace('_', '')}_{per_kp[b].replace('_', '')}"
            for a, b in zip(i, j, strict=True)
        ]
        cols.add(names, np.hypot(px[:, j] - px[:, i], py[:, j] - py[:, i]))
    if config.angles:
        _add_angles(cols, x, y, agents, kps)
    if config.mask_features and tracks is not None:
        _add_mask_features(cols, tracks, fps, config.max_gap)
    flags_interp = plan.fill.reshape(t_len, n_agents, n_kp).any(-1)
    flags_gap = plan.missing.reshape(t_len, n_agents, n_kp).any(-1)
    cols.add([f"{a}_interp_flag" for a in agents], flags_interp)
    cols.add([f"{a}_gap_flag" for a in agents], flags_gap)
    return cols.result()


def _add_angles(
    cols: _Columns, x: np.ndarray, y: np.ndarray, agents: list[str], kps: list[str]
) -> None:
    t_len, n_agents, n_kp = x.shape
    cx, cy, ux, uy = body_axis(x, y)
    cols.add([f"{a}_axis_sin" for a in agents], uy)
    cols.add([f"{a}_axis_cos" for a in agents], ux)
    i, j = np.triu_indices(n_kp, 1)
    pair_sin, pair_cos = _unit(x[:, :, j] - x[:, :, i], y[:, :, j] - y[:, :, i])  # (T, N, P)
    pairs = [f"{kps[a]}_{kps[b]}" for a, b in zip(i, j, strict=True)]
    cols.add([f"{a}_{p}_sin" for a in agents for p in pairs], pair_sin)
    cols.add([f"{a}_{p}_cos" for a in agents for p in pairs], pair_cos)
    for n in range(n_agents):
        for m in range(n_agents):
            if m == n:
                continue
            b_sin, b_cos = _unit(cx[:, m] - cx[:, n], cy[:, m] - cy[:, n])
            s, c = _rotate(b_sin, b_cos, uy[:, n], ux[:, n])
            cols.add(
                [f"{agents[n]}_bearing_{agents[m]}_sin", f"{agents[n]}_bearing_{agents[m]}_cos"],
                np.stack([s, c], axis=1),
            )
            if m > n:
                s, c = _rotate(uy[:, m], ux[:, m], uy[:, n], ux[:, n])
                cols.add(
                    [
                        f"{agents[n]}_{agents[m]}_heading_sin",
                        f"{agents[n]}_{agents[m]}_heading_cos",
                    ],
                    np.stack([s, c], axis=1),
                )
            s, c = _rotate(pair_sin[:, n], pair_cos[:, n], b_sin[:, None], b_cos[:, None])
            cols.add([f"{agents[n]}_{p}_rel_{agents[m]}_sin" for p in pairs], s)
            cols.add([f"{agents[n]}_{p}_rel_{agents[m]}_cos" for p in pairs], c)


def _add_mask_features(cols: _Columns, tracks: TrackSeries, fps: float, max_gap: int) -> None:
    t_len, n_agents = tracks.cx.shape
    agents = [f"a{n + 1}" for n in range(n_agents)]
    missing = np.isnan(tracks.cx) | np.isnan(tracks.cy)
    plan = plan_gaps(missing, max_gap)

    def filled(arr: np.ndarray) -> np.ndarray:
        return apply_gaps(np.where(missing, np.nan, arr.astype(np.float64)), plan)

    cx, cy = filled(tracks.cx), filled(tracks.cy)
    # Interpolate the doubled angle as a vector: an ellipse at 179 degrees is next to one at 1.
    c2, s2 = filled(np.cos(2 * tracks.angle)), filled(np.sin(2 * tracks.angle))
    s2, c2 = _unit(c2, s2)
    cols.add([f"mask_{a}_area" for a in agents], filled(tracks.area))
    cols.add(
        [f"mask_{a}_speed" for a in agents], np.hypot(derivative(cx, fps), derivative(cy, fps))
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = filled(tracks.minor) / filled(tracks.major)
    cols.add([f"mask_{a}_elongation" for a in agents], elong)
    for n in range(n_agents):
        for m in range(n + 1, n_agents):
            names = [
                f"mask_dist_{agents[n]}_{agents[m]}",
                f"mask_heading_{agents[n]}_{agents[m]}_sin2",
                f"mask_heading_{agents[n]}_{agents[m]}_cos2",
            ]
            s, c = _rotate(s2[:, m], c2[:, m], s2[:, n], c2[:, n])
            dist = np.hypot(cx[:, m] - cx[:, n], cy[:, m] - cy[:, n])
            cols.add(names, np.stack([dist, s, c], axis=1))
