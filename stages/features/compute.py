"""Vectorised computation of the generic features (names in :mod:`stages.features`).

Everything works on whole arrays of shape (T, N, K) (frames, agents, keypoints): a few
thousand frames take milliseconds, not seconds. Missing values are NaN throughout; a feature
that depends on a missing value is NaN, never a guess.

:func:`compute_features` takes a whole video; :class:`ChunkedFeatures` computes the same
features a chunk of frames at a time (in memory that does not grow with the video), equal to
:func:`compute_features` to the bit. Most of the computation is local in time: gap filling
looks ``max_gap`` frames each way, smoothing ``smoothing // 2``, the two chained derivatives
two (three in the video's first and last frames, where the differences are one-sided), so a
chunk is computed with :func:`feature_halo` frames of context each side. Three things are
not local, and are carried from chunk to chunk instead: the running sums of the moving
average (a window sum is a difference of two running sums, which in floating point depends on
every earlier frame), the body axis's sign (a product over every earlier frame) and its
orientation towards keypoint 0, decided per run of frames without a gap by a sum over the
whole run, which may end anywhere after the chunk: :meth:`ChunkedFeatures.orient` is a first
pass over the video that finds it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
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
    cx, cy, ux, uy = _principal_axis(x, y)
    sign = np.cumprod(_flip_steps(ux, uy), axis=0)
    ux, uy = ux * sign, uy * sign
    # Per run without a gap, point to the end where keypoint 0 is.
    t_len, n_agents = ux.shape
    gap = np.isnan(ux)
    run_id = np.cumsum(gap, axis=0) + np.arange(n_agents) * (t_len + 1)
    score = _towards_kp0(x, y, cx, cy, ux, uy)
    totals = np.bincount(run_id.ravel(), weights=score.ravel(), minlength=n_agents * (t_len + 1))
    orient = np.where(totals[run_id] < 0, -1.0, 1.0)
    return cx, cy, ux * orient, uy * orient


def _principal_axis(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    """(T, N) centroid and unit first principal axis, in the sign the eigenvector came out."""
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
    return cx, cy, np.cos(theta), np.sin(theta)


def _flip_steps(ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
    """-1 where the axis turned by more than 90 degrees since the previous frame, else 1.

    At video frame rates such a turn means the eigenvector's sign flipped, not the animal.
    The first frame (of the arrays given) gets 1.
    """
    step = np.ones_like(ux)
    with np.errstate(invalid="ignore"):
        step[1:] = np.where(ux[1:] * ux[:-1] + uy[1:] * uy[:-1] < 0, -1.0, 1.0)
    return step


def _towards_kp0(x, y, cx, cy, ux, uy) -> np.ndarray:
    """How far keypoint 0 lies along the axis from the centroid (0 where unknown)."""
    return np.nan_to_num((x[..., 0] - cx) * ux + (y[..., 0] - cy) * uy)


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
    _check_fps(fps)
    return _features(kp, fps, config, tracks, _WholeVideo(config.smoothing))


def _check_fps(fps: float) -> None:
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")


class _WholeVideo:
    """How :func:`_features` works on a whole video: every frame is output, nothing carried."""

    core = slice(None)

    def __init__(self, window: int):
        self.window = window

    def smooth(self, name: str, values: np.ndarray) -> np.ndarray:
        return smooth(values, self.window)

    def axis(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        return body_axis(x, y)


def _positions(kp: KeypointSeries, config: FeaturesConfig, frames) -> tuple:
    """Gap plan, filling function and the filled, smoothed positions (all frames of ``kp``)."""
    t_len, n_agents, n_kp = kp.shape
    missing = np.isnan(kp.x) | np.isnan(kp.y)
    plan = plan_gaps(missing.reshape(t_len, -1), config.max_gap)

    def filled(arr: np.ndarray) -> np.ndarray:
        arr = np.where(missing, np.nan, arr.astype(np.float64))
        return apply_gaps(arr.reshape(t_len, -1), plan).reshape(t_len, n_agents, n_kp)

    x = frames.smooth("x", filled(kp.x))
    y = frames.smooth("y", filled(kp.y))
    return plan, filled, x, y


def _features(
    kp: KeypointSeries,
    fps: float,
    config: FeaturesConfig,
    tracks: TrackSeries | None,
    frames,
) -> dict[str, np.ndarray]:
    """The features of the frames ``frames.core`` of ``kp`` (and ``tracks``).

    What needs neighbouring frames (gaps, smoothing, derivatives) is computed on all the
    frames given; the rest only on the output frames. ``frames`` smooths (``smooth``) and
    orients the body axis (``axis``): :class:`_WholeVideo`, or a chunk of
    :class:`ChunkedFeatures`.
    """
    t_len, n_agents, n_kp = kp.shape
    agents = [f"a{a}" for a in kp.agents]
    kps = [kp_label(k, n_kp) for k in range(n_kp)]
    per_kp = [f"{a}_{k}" for a in agents for k in kps]
    core = frames.core

    plan, filled, x, y = _positions(kp, config, frames)
    xc, yc = x[core], y[core]
    n_out = xc.shape[0]
    cols = _Columns()

    if config.positions:
        cols.add([f"{p}_x" for p in per_kp], xc)
        cols.add([f"{p}_y" for p in per_kp], yc)
    if config.include_confidence and kp.confidence is not None:
        cols.add([f"{p}_conf" for p in per_kp], filled(kp.confidence)[core])
    if config.include_covariance and kp.var_x is not None:
        for name in ("var_x", "var_y", "cov_xy"):
            cols.add([f"{p}_{name}" for p in per_kp], filled(getattr(kp, name))[core])
    if config.speed:
        vx, vy = derivative(x, fps), derivative(y, fps)
        cols.add([f"{p}_speed" for p in per_kp], np.hypot(vx[core], vy[core]))
        ax, ay = derivative(vx, fps), derivative(vy, fps)
        cols.add([f"{p}_accel" for p in per_kp], np.hypot(ax[core], ay[core]))
    if config.distances:
        px, py = xc.reshape(n_out, -1), yc.reshape(n_out, -1)
        i, j = np.triu_indices(n_agents * n_kp, 1)
        names = [
            f"dist_{per_kp[a].replace('_', '')}_{per_kp[b].replace('_', '')}"
            for a, b in zip(i, j, strict=True)
        ]
        cols.add(names, np.hypot(px[:, j] - px[:, i], py[:, j] - py[:, i]))
    if config.angles:
        _add_angles(cols, xc, yc, agents, kps, frames.axis(x, y))
    if config.mask_features and tracks is not None:
        _add_mask_features(cols, tracks, fps, config.max_gap, core)
    flags_interp = plan.fill.reshape(t_len, n_agents, n_kp)[core].any(-1)
    flags_gap = plan.missing.reshape(t_len, n_agents, n_kp)[core].any(-1)
    cols.add([f"{a}_interp_flag" for a in agents], flags_interp)
    cols.add([f"{a}_gap_flag" for a in agents], flags_gap)
    return cols.result()


def _add_angles(
    cols: _Columns,
    x: np.ndarray,
    y: np.ndarray,
    agents: list[str],
    kps: list[str],
    axis: tuple[np.ndarray, ...],
) -> None:
    t_len, n_agents, n_kp = x.shape
    cx, cy, ux, uy = axis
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


def _add_mask_features(
    cols: _Columns, tracks: TrackSeries, fps: float, max_gap: int, core: slice
) -> None:
    """Mask features of the frames ``core`` (gaps and speeds computed on all of ``tracks``)."""
    t_len, n_agents = tracks.cx.shape
    agents = [f"a{n + 1}" for n in range(n_agents)]
    missing = np.isnan(tracks.cx) | np.isnan(tracks.cy)
    plan = plan_gaps(missing, max_gap)

    def filled(arr: np.ndarray) -> np.ndarray:
        return apply_gaps(np.where(missing, np.nan, arr.astype(np.float64)), plan)

    cx, cy = filled(tracks.cx), filled(tracks.cy)
    # Interpolate the doubled angle as a vector: an ellipse at 179 degrees is next to one at 1.
    c2, s2 = filled(np.cos(2 * tracks.angle)), filled(np.sin(2 * tracks.angle))
    s2, c2 = _unit(c2[core], s2[core])
    cols.add([f"mask_{a}_area" for a in agents], filled(tracks.area)[core])
    cols.add(
        [f"mask_{a}_speed" for a in agents],
        np.hypot(derivative(cx, fps)[core], derivative(cy, fps)[core]),
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = filled(tracks.minor)[core] / filled(tracks.major)[core]
    cols.add([f"mask_{a}_elongation" for a in agents], elong)
    cx, cy = cx[core], cy[core]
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


# ---------------------------------------------------------------- chunk by chunk

_DERIVATIVE_REACH = 3
"""Frames each way the acceleration (a derivative of a derivative) of a frame depends on:
two with central differences, three in the first and last frame (second-order one-sided
differences of second-order one-sided differences)."""


def feature_halo(config: FeaturesConfig) -> int:
    """Frames of context each side of a chunk for its features to equal the whole video's.

    Filling a gap looks ``max_gap`` frames each way (a longer gap, which stays missing, is
    told apart by an observed frame within ``max_gap`` of it, so the context must reach that
    far from every frame that later steps read), the moving average ``smoothing // 2``, and
    the speed and acceleration :data:`_DERIVATIVE_REACH` frames. The mask features need
    ``max_gap + 1``, which is less.
    """
    half = config.smoothing // 2 if config.smoothing > 1 else 0
    return config.max_gap + half + _DERIVATIVE_REACH


@dataclass(frozen=True)
class Chunk:
    """Output frames ``core_start..core_stop-1``, computed from frames ``start..stop-1``."""

    start: int
    stop: int
    core_start: int
    core_stop: int

    @property
    def core(self) -> slice:
        """The output frames, as a slice of the arrays of frames ``start..stop-1``."""
        return slice(self.core_start - self.start, self.core_stop - self.start)


def frame_chunks(n_frames: int, chunk_frames: int, halo: int) -> list[Chunk]:
    """Consecutive chunks of ``chunk_frames`` output frames, each widened by ``halo`` frames
    each side where the video has them."""
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    return [
        Chunk(
            max(c - halo, 0),
            min(c + chunk_frames + halo, n_frames),
            c,
            min(c + chunk_frames, n_frames),
        )
        for c in range(0, n_frames, chunk_frames)
    ]


class _RunningSmooth:
    """:func:`smooth`, a chunk at a time, with the running sums carried between chunks.

    :func:`smooth` takes each window's sum as the difference of two running sums from the
    video's first frame; in floating point that difference depends on every earlier value, so
    the running sums are carried over, not restarted per chunk. A chunk's smoothed values are
    computed for its output frames and :data:`_DERIVATIVE_REACH` frames each side (what the
    derivatives read); the other frames of the chunk are NaN.
    """

    def __init__(self, window: int, n_frames: int):
        self.window = window
        self.n_frames = n_frames
        self._at = 0  # the running sums below are those before frame _at
        self._sum: np.ndarray | None = None
        self._count: np.ndarray | None = None

    def _first_sum(self, core_start: int) -> int:
        """The first running-sum index a chunk's smoothed frames read."""
        return max(max(core_start - _DERIVATIVE_REACH, 0) - self.window // 2, 0)

    def __call__(self, values: np.ndarray, chunk: Chunk) -> np.ndarray:
        if self.window <= 1:
            return values
        t_len, half = self.n_frames, self.window // 2
        a = chunk.start
        lo_out = max(chunk.core_start - _DERIVATIVE_REACH, 0)
        hi_out = min(chunk.core_stop + _DERIVATIVE_REACH, t_len)
        q = self._first_sum(chunk.core_start)
        r = min(hi_out + half, t_len)
        flat = values.reshape(values.shape[0], -1)
        valid = ~np.isnan(flat)
        part = np.where(valid, flat, 0.0)[q - a : r - a]
        count = valid[q - a : r - a]
        # csum[i] = the video's running sum before frame q + i, exactly as smooth() has it.
        if q == 0:
            zero = np.zeros((1, flat.shape[1]))
            csum = np.concatenate([zero, np.cumsum(part, axis=0)])
            ccnt = np.concatenate([zero, np.cumsum(count, axis=0)])
        else:
            if self._at != q:
                raise AssertionError(f"chunks out of order: running sums at {self._at}, need {q}")
            csum = np.cumsum(np.concatenate([self._sum[None], part]), axis=0)
            ccnt = np.cumsum(np.concatenate([self._count[None], count]), axis=0)
        frames = np.arange(lo_out, hi_out)
        lo = np.clip(frames - half, 0, t_len) - q
        hi = np.clip(frames + half + 1, 0, t_len) - q
        out = np.full(flat.shape, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[lo_out - a : hi_out - a] = (csum[hi] - csum[lo]) / (ccnt[hi] - ccnt[lo])
        out[~valid] = np.nan
        q_next = self._first_sum(chunk.core_stop)
        if q_next > 0:
            self._at = q_next
            self._sum, self._count = csum[q_next - q].copy(), ccnt[q_next - q].copy()
        return out.reshape(values.shape)


class _RunningAxis:
    """:func:`body_axis`, a chunk at a time: the flip signs and gap-run numbers carried over.

    A first pass (:meth:`observe`) sums, per agent and run of frames without a gap, how far
    keypoint 0 lies along the axis, in the order :func:`body_axis`'s ``np.bincount`` adds
    (frame after frame, from 0), and keeps whether each run's total is negative; the second
    pass (:meth:`__call__`) orients each chunk's axes with it.
    """

    def __init__(self, n_agents: int, negative: list[np.ndarray] | None = None):
        self.sign = np.ones(n_agents)  # the flip sign of the last frame so far
        self.run = np.zeros(n_agents, np.int64)  # the gap-run number of the last frame so far
        self.negative = negative
        self._open = np.zeros(n_agents)  # the sum so far of the last run (first pass)
        self._done: list[list[np.ndarray]] = [[] for _ in range(n_agents)]

    def _signed(self, x: np.ndarray, y: np.ndarray, core: slice):
        cx, cy, ux, uy = _principal_axis(x, y)
        # The step of the first output frame compares it with the frame before (context), or
        # is 1 in the video's first frame, which is also the first of its chunk.
        step = _flip_steps(ux, uy)[core]
        sign = self.sign * np.cumprod(step, axis=0)
        if len(sign):
            self.sign = sign[-1]
        ux, uy = ux[core] * sign, uy[core] * sign
        run = self.run + np.cumsum(np.isnan(ux), axis=0)
        first_run = self.run
        if len(run):
            self.run = run[-1]
        return cx[core], cy[core], ux, uy, run, first_run

    def observe(self, x: np.ndarray, y: np.ndarray, core: slice) -> None:
        """First pass: add one chunk's frames to the per-run sums."""
        cx, cy, ux, uy, run, first_run = self._signed(x, y, core)
        score = _towards_kp0(x[core], y[core], cx, cy, ux, uy)
        for n in range(len(first_run)):
            # The open run's sum so far goes first, so every frame adds in body_axis's order.
            totals = np.bincount(
                np.concatenate([[0], run[:, n] - first_run[n]]),
                weights=np.concatenate([[self._open[n]], score[:, n]]),
            )
            self._done[n].append(totals[:-1] < 0)
            self._open[n] = totals[-1]

    def orientation(self) -> list[np.ndarray]:
        """After the first pass: per agent, whether each run's axis is turned round."""
        return [np.concatenate([*done, [self._open[n] < 0]]) for n, done in enumerate(self._done)]

    def __call__(self, x: np.ndarray, y: np.ndarray, core: slice) -> tuple[np.ndarray, ...]:
        """Second pass: centroid and oriented axis of one chunk's output frames."""
        cx, cy, ux, uy, run, _ = self._signed(x, y, core)
        orient = np.ones_like(ux)
        for n, negative in enumerate(self.negative):
            orient[:, n] = np.where(negative[run[:, n]], -1.0, 1.0)
        return cx, cy, ux * orient, uy * orient


class _ChunkFrames:
    """How :func:`_features` works on one chunk of :class:`ChunkedFeatures`."""

    def __init__(self, chunk: Chunk, smoothers: dict[str, _RunningSmooth], axis: _RunningAxis):
        self.chunk = chunk
        self.core = chunk.core
        self._smoothers = smoothers
        self._axis = axis

    def smooth(self, name: str, values: np.ndarray) -> np.ndarray:
        return self._smoothers[name](values, self.chunk)

    def axis(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        return self._axis(x, y, self.core)


class ChunkedFeatures:
    """:func:`compute_features` of a video, one chunk of frames at a time, equal to the bit.

    Memory grows with ``chunk_frames`` and the context, not with the video (apart from one
    flag per agent and run of frames without a gap, kept by :meth:`orient`). Use:

    1. with ``config.angles``, :meth:`orient` over the keypoints of every chunk of
       :attr:`chunks` (frames ``chunk.start..chunk.stop-1``, only ``x`` and ``y`` are read);
    2. :meth:`compute` over the keypoints (and tracks) of every chunk again, in order: it
       yields the features of each chunk's output frames ``chunk.core_start..core_stop-1``.
    """

    def __init__(
        self, fps: float, config: FeaturesConfig, n_frames: int, n_agents: int, chunk_frames: int
    ):
        _check_fps(fps)
        self.fps = fps
        self.config = config
        self.n_frames = n_frames
        self.n_agents = n_agents
        self.chunks = frame_chunks(n_frames, chunk_frames, feature_halo(config))
        self._negative: list[np.ndarray] | None = None

    @property
    def needs_orientation(self) -> bool:
        """Whether :meth:`orient` must run first (the body-axis features are on)."""
        return self.config.angles

    def _pass(self, axis: _RunningAxis):
        smoothers = {k: _RunningSmooth(self.config.smoothing, self.n_frames) for k in ("x", "y")}
        return [_ChunkFrames(chunk, smoothers, axis) for chunk in self.chunks]

    def _check(self, chunk: Chunk, kp: KeypointSeries) -> None:
        if kp.shape[0] != chunk.stop - chunk.start or kp.shape[1] != self.n_agents:
            raise ValueError(
                f"keypoints of shape {kp.shape} for frames {chunk.start}..{chunk.stop - 1} "
                f"of {self.n_agents} agents"
            )

    def orient(self, windows: Iterable[KeypointSeries]) -> None:
        """First pass: the body axis's orientation per run of frames, from every chunk."""
        axis = _RunningAxis(self.n_agents)
        for f, kp in zip(self._pass(axis), windows, strict=True):
            self._check(f.chunk, kp)
            _, _, x, y = _positions(kp, self.config, f)
            axis.observe(x, y, f.core)
        self._negative = axis.orientation()

    def compute(
        self, windows: Iterable[tuple[KeypointSeries, TrackSeries | None]]
    ) -> Iterator[dict[str, np.ndarray]]:
        """Second pass: the features of each chunk's output frames, chunk after chunk."""
        if self.needs_orientation and self._negative is None:
            raise RuntimeError("ChunkedFeatures.orient must run before compute (angles are on)")
        frames = self._pass(_RunningAxis(self.n_agents, self._negative))
        for f, (kp, tracks) in zip(frames, windows, strict=True):
            self._check(f.chunk, kp)
            yield _features(kp, self.fps, self.config, tracks, f)


def compute_features_chunked(
    kp: KeypointSeries,
    fps: float,
    config: FeaturesConfig,
    tracks: TrackSeries | None = None,
    chunk_frames: int = 4096,
) -> dict[str, np.ndarray]:
    """:func:`compute_features` through :class:`ChunkedFeatures` (whole arrays in, whole out).

    For tests and callers that hold the whole video anyway; the stage streams its inputs.
    """
    stream = ChunkedFeatures(fps, config, kp.shape[0], kp.shape[1], chunk_frames)

    def window(chunk: Chunk) -> KeypointSeries:
        arrays = {
            name: None if getattr(kp, name) is None else getattr(kp, name)[chunk.start : chunk.stop]
            for name in ("x", "y", "confidence", "var_x", "var_y", "cov_xy")
        }
        return KeypointSeries(**arrays, agents=kp.agents)

    def track_window(chunk: Chunk) -> TrackSeries | None:
        if tracks is None:
            return None
        return TrackSeries(
            **{
                name: getattr(tracks, name)[chunk.start : chunk.stop]
                for name in ("cx", "cy", "area", "angle", "major", "minor")
            }
        )

    if stream.needs_orientation:
        stream.orient(window(c) for c in stream.chunks)
    parts = list(stream.compute((window(c), track_window(c)) for c in stream.chunks))
    return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
