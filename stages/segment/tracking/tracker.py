"""The identity tracker of ``method: background``: one assignment of segments to agents per frame.

Per frame (:meth:`Tracker.update`):

1. Every recently seen agent predicts its mask (last mask shifted by its velocity) and claims
   the blob its prediction overlaps most (or the nearest blob within the motion gate).
2. A blob claimed by several agents is split among them (:meth:`Tracker._split`, with the
   splitters of :mod:`stages.segment.tracking.blobs`); a blob too large for one animal that
   nobody else claims, while agents are missing, is split by k-means.
3. Agents and segments are matched by the Hungarian algorithm
   (:func:`scipy.optimize.linear_sum_assignment`) on a cost mixing predicted-centroid
   distance, 1 - IoU with the predicted mask and the change of area, with a motion gate
   (:meth:`Tracker._cost`, :meth:`Tracker._gate`).
4. Left-over segments that overlap a matched agent's prediction are fragments of it (joined);
   in ``fixed`` mode, a lost agent takes the best remaining segment outside the gate
   (flagged uncertain); in ``variable`` mode, other segments are births.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from stages.segment import FRAGMENTED, MERGED, UNCERTAIN
from stages.segment.background import Blob, as_u8
from stages.segment.tracking.blobs import (
    Segment,
    join_segments,
    overlap,
    split_gmm,
    split_kmeans,
    split_seeded,
)

# The package's name, which the tracker's log lines have always carried (the CLI prints it).
log = logging.getLogger(__package__)

_INFEASIBLE = 1e6


@dataclass
class AgentState:
    """What the tracker remembers of one agent slot."""

    slot: int
    seen: bool = False
    x0: int = 0
    y0: int = 0
    mask: np.ndarray | None = None
    mask_px: int = 0  # pixels of ``mask``
    cx: float = math.nan
    cy: float = math.nan
    vx: float = 0.0
    vy: float = 0.0
    area: float = 0.0
    last_seen: int = -1
    cov: np.ndarray | None = None  # pixel covariance of the current mask
    template_cov: np.ndarray | None = None  # ... of the last mask when alone (size prior)

    def predicted(self, frame: int, max_step: float) -> tuple[int, int, float, float]:
        """Predicted mask offset and centroid at ``frame`` (constant velocity, capped)."""
        dt = max(1, frame - self.last_seen)
        dx, dy = self.vx * dt, self.vy * dt
        norm = math.hypot(dx, dy)
        cap = max_step * dt
        if norm > cap > 0:
            dx, dy = dx * cap / norm, dy * cap / norm
        return (
            self.x0 + int(round(dx)),
            self.y0 + int(round(dy)),
            self.cx + dx,
            self.cy + dy,
        )


@dataclass
class Observation:
    """The tracker's result for one slot in one frame."""

    segment: Segment | None
    cost: float = 0.0
    flags: int = 0
    group: int = -1  # index of the merged blob it shared with other agents, else -1


def _pixel_cov(mask: np.ndarray) -> np.ndarray:
    """Sample covariance (x, y) of the mask's pixel coordinates, plus a quarter pixel."""
    m = cv2.moments(as_u8(mask), binaryImage=True)
    n = m["m00"]
    if n < 3:
        return np.eye(2)
    cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / (n - 1)
    return cov + 0.25 * np.eye(2)


class Tracker:
    """Frame-by-frame identity tracker (see the module docstring).

    Parameters
    ----------
    n_agents
        Number of agent slots (``fixed``) or the maximum (``variable``).
    animal_area
        Typical area of one animal, in pixels: sets the length scale of all distances.
    mode
        ``fixed`` or ``variable``.
    max_speed
        Motion gate, in animal lengths per frame.
    weight_distance, weight_iou, weight_area
        Weights of the cost terms.
    max_missing
        ``variable`` mode: frames before an unseen agent's slot is freed.
    split
        How merged blobs are divided: ``gmm`` (:func:`split_gmm`) or ``watershed``
        (:func:`split_seeded`).
    split_thin
        ``gmm``: opening radius, in animal lengths, of the bodies that the mixture is fitted
        to (``thin_radius`` of :func:`split_gmm`).
    """

    def __init__(
        self,
        n_agents: int,
        animal_area: float,
        mode: str = "fixed",
        max_speed: float = 1.5,
        weight_distance: float = 1.0,
        weight_iou: float = 1.0,
        weight_area: float = 0.5,
        max_missing: int = 25,
        split: str = "gmm",
        split_thin: float = 0.0,
    ):
        self.n = n_agents
        self.split = split
        self.split_thin = split_thin
        self._fitted_cov: dict[int, np.ndarray] = {}
        self.area = float(animal_area)
        self.length = math.sqrt(self.area)
        self.mode = mode
        self.max_speed = max_speed
        self.w = (weight_distance, weight_iou, weight_area)
        self.max_missing = max_missing
        self.states = [AgentState(slot=i + 1) for i in range(n_agents)]

    # ------------------------------------------------------------------ helpers

    def _active(self, frame: int) -> list[AgentState]:
        return [s for s in self.states if s.seen]

    def _gate(self, state: AgentState, frame: int) -> float:
        dt = max(1, frame - state.last_seen)
        return (self.max_speed * dt + 0.5) * self.length

    def _cost(self, state: AgentState, seg: Segment, frame: int, gated: bool = True) -> float:
        mx, my, pcx, pcy = state.predicted(frame, self.max_speed * self.length)
        dist = math.hypot(seg.cx - pcx, seg.cy - pcy)
        if gated and dist > self._gate(state, frame):
            return _INFEASIBLE
        inter = overlap(mx, my, state.mask, seg.x0, seg.y0, seg.mask)
        iou = inter / max(1, state.mask_px + seg.area - inter)
        darea = abs(math.log(max(seg.area, 1) / max(state.area, 1)))
        wd, wi, wa = self.w
        return wd * dist / self.length + wi * (1 - iou) + wa * darea

    def _segments(self, frame: int, blobs: list[Blob], gray: np.ndarray) -> list[Segment]:
        """Blobs, with merged ones split among the agents that claim them."""
        active = [s for s in self._active(frame) if frame - s.last_seen <= 2]
        claims: dict[int, list[AgentState]] = {}
        for st in active:
            mx, my, pcx, pcy = st.predicted(frame, self.max_speed * self.length)
            best, best_ov = None, 0
            for j, b in enumerate(blobs):
                ov = overlap(mx, my, st.mask, b.x0, b.y0, b.mask)
                if ov > best_ov:
                    best, best_ov = j, ov
            if best is None and blobs:
                d = [math.hypot(b.cx - pcx, b.cy - pcy) for b in blobs]
                j = int(np.argmin(d))
                if d[j] <= self._gate(st, frame):
                    best = j
            if best is not None:
                claims.setdefault(best, []).append(st)
        segments: list[Segment] = []
        for j, b in enumerate(blobs):
            owners = claims.get(j, [])
            if len(owners) >= 2:
                ref = np.mean([o.area for o in owners])
                # A blob too small for all its claimants keeps the best-overlapping ones.
                fit = max(1, int(b.area // (0.55 * ref)))
                if fit < len(owners):
                    owners = sorted(
                        owners,
                        key=lambda o: (
                            -overlap(
                                *o.predicted(frame, self.max_speed * self.length)[:2],
                                o.mask,
                                b.x0,
                                b.y0,
                                b.mask,
                            )
                        ),
                    )[:fit]
            if len(owners) >= 2:
                segments.extend(self._split(frame, b, j, owners, gray))
            else:
                seg = Segment(b.x0, b.y0, b.mask, j)
                if owners:
                    seg.owner = owners[0].slot
                segments.append(seg)
        # Fewer segments than agents and a blob big enough for several: split without seeds.
        if self.mode == "fixed":
            deficit = self.n - len(segments)
            for seg in sorted(segments, key=lambda s: -s.area):
                if deficit <= 0:
                    break
                if seg.merged:
                    continue
                k = int(round(seg.area / self.area))
                if k < 2:
                    continue
                k = min(k, deficit + 1)
                blob = Blob(seg.x0, seg.y0, seg.mask)
                parts = split_kmeans(blob, seg.blob, k)
                if len(parts) > 1:
                    segments.remove(seg)
                    segments.extend(parts)
                    deficit -= len(parts) - 1
        return segments

    def _split(
        self, frame, blob: Blob, index: int, owners: list[AgentState], gray
    ) -> list[Segment]:
        """Split a blob claimed by several agents (``split`` method of the tracker)."""
        step = self.max_speed * self.length
        if self.split == "watershed":
            seeds = []
            for o in owners:
                mx, my, pcx, pcy = o.predicted(frame, step)
                seeds.append((o.slot, mx, my, o.mask, pcx, pcy))
            return split_seeded(blob, index, seeds, gray)
        agents = []
        for o in owners:
            _, _, pcx, pcy = o.predicted(frame, step)
            cov = o.cov if o.cov is not None else _pixel_cov(o.mask)
            template = o.template_cov if o.template_cov is not None else cov
            agents.append((o.slot, pcx, pcy, cov, template))
        r = int(round(self.split_thin * self.length))
        parts, covs = split_gmm(blob, index, agents, thin_radius=r)
        self._fitted_cov.update({o.slot: c for o, c in zip(owners, covs, strict=True)})
        return parts

    # ------------------------------------------------------------------ update

    def update(self, frame: int, blobs: list[Blob], gray: np.ndarray) -> list[Observation]:
        """Assign this frame's blobs to agent slots; returns one observation per slot."""
        if self.mode == "variable":
            for st in self.states:
                if st.seen and frame - st.last_seen > self.max_missing:
                    self.states[st.slot - 1] = AgentState(slot=st.slot)
        self._fitted_cov = {}
        segments = self._segments(frame, blobs, gray)
        obs = [Observation(None) for _ in self.states]
        seen = [s for s in self.states if s.seen]
        fresh = [s for s in self.states if not s.seen]
        used: set[int] = set()
        cost = np.full((len(seen), len(segments)), _INFEASIBLE)
        for i, st in enumerate(seen):
            for j, seg in enumerate(segments):
                cost[i, j] = self._cost(st, seg, frame)
        if seen and segments:
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] < _INFEASIBLE:
                    obs[seen[i].slot - 1] = Observation(segments[j], cost[i, j])
                    used.add(j)
            self._flag_ambiguous(obs, seen, segments, cost)
        left = [j for j in range(len(segments)) if j not in used]
        # Fragments: left-over pieces inside a matched agent's prediction.
        for j in list(left):
            seg = segments[j]
            for st in seen:
                o = obs[st.slot - 1]
                if o.segment is None:
                    continue
                mx, my, _, _ = st.predicted(frame, self.max_speed * self.length)
                if overlap(mx, my, st.mask, seg.x0, seg.y0, seg.mask) > 0.2 * seg.area:
                    o.segment = join_segments(o.segment, seg)
                    o.flags |= FRAGMENTED
                    left.remove(j)
                    break
        # Lost agents (fixed mode) take the best remaining segment, whatever the distance.
        lost = [st for st in seen if obs[st.slot - 1].segment is None]
        big = [j for j in left if segments[j].area >= 0.4 * self.area]
        if self.mode == "fixed" and lost and big:
            c = np.array(
                [[self._cost(st, segments[j], frame, gated=False) for j in big] for st in lost]
            )
            for i, jj in zip(*linear_sum_assignment(c), strict=True):
                obs[lost[i].slot - 1] = Observation(segments[big[jj]], c[i, jj], UNCERTAIN)
                left.remove(big[jj])
        # Never-seen slots (start, or births in variable mode) take the rest, in raster order.
        births = sorted(
            (j for j in left if segments[j].area >= 0.4 * self.area),
            key=lambda j: (segments[j].cy, segments[j].cx),
        )
        for st, j in zip(fresh, births, strict=False):
            obs[st.slot - 1] = Observation(segments[j], 0.0)
            left.remove(j)
        for j in left:
            log.debug(
                "frame %d: dropped segment of %d px at (%.0f, %.0f)",
                frame,
                segments[j].area,
                segments[j].cx,
                segments[j].cy,
            )
        self._commit(frame, obs)
        return obs

    def _flag_ambiguous(self, obs, seen, segments, cost, margin: float = 0.25) -> None:
        """Flag matched pairs whose swapped assignment costs nearly the same."""
        matched = []
        for i, st in enumerate(seen):
            seg = obs[st.slot - 1].segment
            if seg is not None:
                matched.append((i, next(j for j, s in enumerate(segments) if s is seg)))
        for (i, a), (k, b) in itertools.combinations(matched, 2):
            if cost[i, b] >= _INFEASIBLE or cost[k, a] >= _INFEASIBLE:
                continue
            if cost[i, b] + cost[k, a] - cost[i, a] - cost[k, b] < margin:
                obs[seen[i].slot - 1].flags |= UNCERTAIN
                obs[seen[k].slot - 1].flags |= UNCERTAIN

    def _commit(self, frame: int, obs: list[Observation]) -> None:
        blob_users: dict[int, list[int]] = {}
        blob_users_all: dict[int, list[int]] = {}
        for st, o in zip(self.states, obs, strict=True):
            if o.segment is not None:
                blob_users_all.setdefault(o.segment.blob, []).append(st.slot)
        for st, o in zip(self.states, obs, strict=True):
            seg = o.segment
            if seg is None:
                continue
            blob_users.setdefault(seg.blob, []).append(st.slot)
            if seg.merged:
                o.flags |= MERGED
            if seg.uncertain:
                o.flags |= UNCERTAIN
            if st.seen:
                dt = max(1, frame - st.last_seen)
                vx, vy = (seg.cx - st.cx) / dt, (seg.cy - st.cy) / dt
                st.vx, st.vy = 0.5 * st.vx + 0.5 * vx, 0.5 * st.vy + 0.5 * vy
                if not seg.merged:
                    st.area = 0.8 * st.area + 0.2 * seg.area
            else:
                st.vx = st.vy = 0.0
                st.area = seg.area if not seg.merged else self.area
            if seg.merged and st.slot in self._fitted_cov:
                st.cov = self._fitted_cov[st.slot]
            else:
                st.cov = _pixel_cov(seg.mask)
            if not seg.merged and len(blob_users_all.get(seg.blob, [])) <= 1:
                st.template_cov = st.cov
            st.seen = True
            st.x0, st.y0, st.mask, st.mask_px = seg.x0, seg.y0, seg.mask, seg.area
            st.cx, st.cy = seg.cx, seg.cy
            st.last_seen = frame
        for o in obs:
            if o.segment is not None and len(blob_users.get(o.segment.blob, [])) > 1:
                o.group = o.segment.blob
                o.flags |= MERGED
