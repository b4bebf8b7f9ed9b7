"""The heading of each agent: its mask's long axis, with the head/tail sign resolved by motion.

A mask's moment ellipse gives the body axis only modulo pi: it cannot tell head from tail. Most
animals walk forwards, so the sign is chosen from the direction of motion, per *run* (a stretch
of consecutive frames in which the agent is present and its axis turns smoothly):

1. within a run, the axis angle is unwrapped over time (each frame takes whichever of
   ``angle`` and ``angle + pi`` is nearer the previous frame's heading), so the sign stays
   consistent along the run;
2. the run's velocity is a central difference of the centroid over ``lag`` frames each side;
3. every frame of the run moving at least at the run's median speed votes +1 when the unwrapped
   axis points along its velocity and -1 when against; a negative total flips the whole run.

A frame whose mask is nearly round (``elongation`` = major / minor below ``min_elongation``) has
no trustworthy axis: it keeps the previous frame's heading instead of ending the run, so a
courting fly with spread wings, whose grown mask is briefly round, does not flip head and tail.

A run ends where the agent is absent, where frame numbers skip, or where the axis turns by more
than ``max_turn`` between consecutive frames (a swap of the ellipse axes, or a mask split badly
while animals touch). A run with no vote (the agent stands still, or a single frame) keeps the
sign nearest the previous run's last heading, when there is one.

On the issue-10 fly videos this agreed with the ground-truth head direction in 99.5-99.8% of
frames. It is motion-based: an animal that walks backwards for a whole run, or one that only
ever stands still, gets the wrong (or an arbitrary) sign. A short frame range is most at risk
(a courting fly backed off for all 220 frames of one), so the segment stage tracks up to
``heading_context`` frames of the file on each side of a range and votes on whole runs.
"""

from __future__ import annotations

import math

import numpy as np

MAX_TURN = math.pi / 3
"""Largest frame-to-frame turn of the axis (radians) that continues a run (60 degrees)."""

MIN_ELONGATION = 1.3
"""Masks rounder than this (major / minor axis) carry the previous frame's heading."""


def heading_lag(fps: float | None) -> int:
    """Frames each side of the centroid difference: 0.2 s, at least one frame."""
    if fps is None or not math.isfinite(fps) or fps <= 0:
        return 1
    return max(1, round(fps / 5))


def _wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def resolve_heading(
    cx: np.ndarray,
    cy: np.ndarray,
    angle: np.ndarray,
    present: np.ndarray,
    *,
    frames: np.ndarray | None = None,
    lag: int = 1,
    max_turn: float = MAX_TURN,
    elongation: np.ndarray | None = None,
    min_elongation: float = MIN_ELONGATION,
) -> np.ndarray:
    """The direction each frame's agent faces, from its axis angle (mod pi) and its motion.

    Parameters
    ----------
    cx, cy
        (n,) centroid in frame pixels, one agent's frames in time order.
    angle
        (n,) orientation of the mask's major axis in radians, from +x towards +y (image
        coordinates, y down), known only modulo pi (e.g. in (-pi/2, pi/2]).
    present
        (n,) bool: the agent has a mask in that frame (its values are finite).
    frames
        (n,) frame numbers (increasing); a run also ends where they skip. ``None``:
        consecutive frames.
    lag
        Frames each side of the central difference that gives the velocity.
    max_turn
        Largest axis turn (radians) between consecutive frames within one run.
    elongation
        (n,) major / minor axis ratio of each frame's mask; ``None``: every axis is trusted.
    min_elongation
        Frames with a rounder mask keep the previous frame's heading within a run.

    Returns
    -------
    (n,) float64 heading in [-pi, pi), from +x towards +y; NaN where the agent is absent.
    The unit vector ``(cos h, sin h)`` points from the tail end of the mask to the head end.
    """
    cx, cy, angle = (np.asarray(v, dtype=np.float64) for v in (cx, cy, angle))
    present = np.asarray(present, dtype=bool) & np.isfinite(cx) & np.isfinite(cy)
    present &= np.isfinite(angle)
    n = len(angle)
    if not (len(cx) == len(cy) == len(present) == n):
        raise ValueError(
            f"resolve_heading: cx, cy, angle and present need the same length, got "
            f"{len(cx)}, {len(cy)}, {n}, {len(present)}"
        )
    if lag < 1:
        raise ValueError(f"resolve_heading: lag must be >= 1, got {lag}")
    out = np.full(n, np.nan)
    if n == 0:
        return out
    round_mask = (
        np.zeros(n, bool)
        if elongation is None
        else ~(np.asarray(elongation, dtype=np.float64) >= min_elongation)
    )
    consecutive = np.ones(n - 1, bool) if frames is None else np.diff(np.asarray(frames)) == 1
    # Unwrap across present neighbours; a run break is an absence, a skipped frame or a jump.
    unwrapped = np.full(n, np.nan)
    run_start = np.zeros(n, bool)
    for t in range(n):
        if not present[t]:
            continue
        linked = t > 0 and present[t - 1] and consecutive[t - 1]
        if not linked:
            unwrapped[t] = angle[t]
            run_start[t] = True
            continue
        prev = unwrapped[t - 1]
        if round_mask[t]:
            unwrapped[t] = prev  # no trustworthy axis: hold the heading through it
            continue
        turn = _wrap(angle[t] - prev)
        # The nearer of angle and angle + pi: a turn of at most pi/2 either way.
        step = turn - np.pi if turn >= np.pi / 2 else turn + np.pi if turn < -np.pi / 2 else turn
        if abs(step) > max_turn:
            unwrapped[t] = angle[t]
            run_start[t] = True
        else:
            unwrapped[t] = prev + step
    starts = np.flatnonzero(run_start)
    ends = np.append(starts[1:], n)[: len(starts)]
    last: float | None = None
    for s, e in zip(starts, ends, strict=True):
        e = s + int(np.argmin(present[s:e])) if not present[s:e].all() else e
        h = unwrapped[s:e]
        idx = np.arange(s, e)
        hi, lo = np.minimum(idx + lag, e - 1), np.maximum(idx - lag, s)
        vx, vy = cx[hi] - cx[lo], cy[hi] - cy[lo]
        speed = np.hypot(vx, vy)
        moving = speed >= np.median(speed)
        vote = np.sign(np.cos(h) * vx + np.sin(h) * vy)[moving].sum()
        if vote < 0:
            h = h + np.pi
        elif vote == 0 and last is not None and abs(_wrap(h[0] - last)) > np.pi / 2:
            h = h + np.pi
        out[s:e] = _wrap(h)
        last = float(out[e - 1])
    return out
