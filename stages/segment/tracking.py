"""Identity tracking for ``method: background``: blob splitting, assignment and relinking.

Per frame (:meth:`Tracker.update`):

1. Every recently seen agent predicts its mask (last mask shifted by its velocity) and claims
   the blob its prediction overlaps most (or the nearest blob within the motion gate).
2. A blob claimed by several agents is split among them: by EM on a Gaussian mixture whose
   components start at the agents' predicted positions and keep their sizes
   (:func:`split_gmm`, the default), or by a watershed seeded with their predicted masks
   (:func:`split_seeded`); a blob too large for one animal that nobody else
   claims, while agents are missing, is split by k-means on its pixel coordinates
   (:func:`split_kmeans`), the fallback when there are no seeds (e.g. animals touching in
   the first frame).
3. Agents and segments are matched by the Hungarian algorithm
   (:func:`scipy.optimize.linear_sum_assignment`) on a cost mixing predicted-centroid
   distance, 1 - IoU with the predicted mask and the change of area, with a motion gate.
4. Left-over segments that overlap a matched agent's prediction are fragments of it (joined);
   in ``fixed`` mode, a lost agent takes the best remaining segment outside the gate
   (flagged uncertain); in ``variable`` mode, other segments are births.

After the pass, :func:`relink` revisits every episode in which agents shared a blob: when they
separate, it compares each agent's appearance (area, brightness, length) and motion before
and after, and swaps identities when the swapped reading is clearly cheaper.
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
from stages.segment.background import Blob, area_centroid, as_u8

log = logging.getLogger(__name__)

_INFEASIBLE = 1e6
_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass
class Segment:
    """A candidate agent mask in the current frame (a blob, or a part of a split blob)."""

    x0: int
    y0: int
    mask: np.ndarray
    blob: int
    merged: bool = False
    uncertain: bool = False
    owner: int | None = None

    def __post_init__(self) -> None:
        self.area, cx, cy = area_centroid(self.mask)
        self.cx, self.cy = cx + self.x0, cy + self.y0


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


def overlap(ax: int, ay: int, am: np.ndarray, bx: int, by: int, bm: np.ndarray) -> int:
    """Number of pixels two placed boolean masks share."""
    x0, y0 = max(ax, bx), max(ay, by)
    x1 = min(ax + am.shape[1], bx + bm.shape[1])
    y1 = min(ay + am.shape[0], by + bm.shape[0])
    if x1 <= x0 or y1 <= y0:
        return 0
    a = am[y0 - ay : y1 - ay, x0 - ax : x1 - ax]
    b = bm[y0 - by : y1 - by, x0 - bx : x1 - bx]
    return int(np.count_nonzero(a & b))


def _place(mask: np.ndarray, mx: int, my: int, x0: int, y0: int, shape: tuple[int, int]):
    """``mask`` placed at ``(mx, my)``, cropped to the window at ``(x0, y0)`` of ``shape``."""
    out = np.zeros(shape, bool)
    h, w = shape
    sx0, sy0 = max(mx, x0), max(my, y0)
    sx1, sy1 = min(mx + mask.shape[1], x0 + w), min(my + mask.shape[0], y0 + h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = mask[
            sy0 - my : sy1 - my, sx0 - mx : sx1 - mx
        ]
    return out


def split_seeded(
    blob: Blob,
    blob_index: int,
    seeds: list[tuple[int, int, int, np.ndarray, float, float]],
    gray: np.ndarray,
) -> list[Segment]:
    """Split a merged blob among agents by a watershed seeded with their predicted masks.

    Parameters
    ----------
    blob
        The merged blob.
    blob_index
        Its index in the frame's blob list.
    seeds
        One ``(slot, mask_x0, mask_y0, mask, cx, cy)`` per agent claiming the blob: the
        predicted mask placement and predicted centroid.
    gray
        The frame, whose intensity edges guide the split (flat regions split at equal
        distance from the seeds).

    Returns
    -------
    One segment per seed that received pixels, owned by that seed's slot.
    """
    pad = 2
    h_img, w_img = gray.shape
    x0, y0 = max(0, blob.x0 - pad), max(0, blob.y0 - pad)
    x1, y1 = min(w_img, blob.x1 + pad), min(h_img, blob.y1 + pad)
    shape = (y1 - y0, x1 - x0)
    inside = _place(blob.mask, blob.x0, blob.y0, x0, y0, shape)
    k = len(seeds)
    markers = np.zeros(shape, np.int32)
    claimed = np.zeros(shape, np.int32)
    seed_masks = []
    for _slot, mx, my, m, pcx, pcy in seeds:
        s = _place(m, mx, my, x0, y0, shape) & inside
        eroded = cv2.erode(s.astype(np.uint8), _KERNEL3).astype(bool)
        if eroded.any():
            s = eroded
        if not s.any():
            # The prediction misses the blob: seed at the blob pixel nearest the predicted centre.
            ys, xs = np.nonzero(inside)
            j = int(np.argmin((xs + x0 - pcx) ** 2 + (ys + y0 - pcy) ** 2))
            s = np.zeros(shape, bool)
            s[ys[j], xs[j]] = True
        seed_masks.append(s)
        claimed += s
    for i, s in enumerate(seed_masks):
        markers[s & (claimed == 1)] = i + 1
    markers[~inside] = k + 1
    img = gray[y0:y1, x0:x1]
    lab = cv2.watershed(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), markers)
    # Watershed lines (-1) inside the blob go to the neighbouring agent label.
    bad = inside & ((lab < 1) | (lab > k))
    if bad.any():
        fill = np.where((lab >= 1) & (lab <= k), lab, 0).astype(np.uint8)
        for _ in range(3):
            grown = cv2.dilate(fill, _KERNEL3)
            fill = np.where(fill == 0, grown, fill)
        lab = np.where(bad, fill, lab)
    out = []
    for i, (slot, *_rest) in enumerate(seeds):
        part = (lab == i + 1) & inside
        if part.any():
            out.append(Segment(x0, y0, part, blob_index, merged=True, owner=slot))
    return out


def _pixel_cov(mask: np.ndarray) -> np.ndarray:
    """Sample covariance (x, y) of the mask's pixel coordinates, plus a quarter pixel."""
    m = cv2.moments(as_u8(mask), binaryImage=True)
    n = m["m00"]
    if n < 3:
        return np.eye(2)
    cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / (n - 1)
    return cov + 0.25 * np.eye(2)


def split_gmm(
    blob: Blob,
    blob_index: int,
    agents: list[tuple[int, float, float, np.ndarray, np.ndarray]],
    iterations: int = 5,
    thin_radius: int = 0,
) -> tuple[list[Segment], list[np.ndarray]]:
    """Split a merged blob among agents by EM on a Gaussian mixture of its pixel coordinates.

    Each agent is one component, started at its predicted centroid with its current pixel
    covariance. The M-step updates means and shapes but rescales each covariance to the
    determinant of the agent's template (its covariance when last seen alone), and keeps
    the mixing weights at the template areas: touching animals keep their size, so one
    cannot swallow the other over a long contact.

    Parameters
    ----------
    blob
        The merged blob.
    blob_index
        Its index in the frame's blob list.
    agents
        One ``(slot, cx, cy, cov, template_cov)`` per agent claiming the blob.
    iterations
        EM iterations.
    thin_radius
        Radius (px) of an opening of the blob: the mixture is fitted to, and labels, what
        the opening keeps (the bodies), and the thin parts it removes (tails, legs) then
        join the part they grow from. Not applied when the opening keeps under half the
        blob. 0: every pixel.

    Returns
    -------
    segments
        One segment per agent that received pixels, owned by that agent's slot.
    covariances
        The fitted covariance of every agent (same order as ``agents``).
    """
    body = blob.mask
    if thin_radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * thin_radius + 1,) * 2)
        opened = cv2.morphologyEx(as_u8(blob.mask), cv2.MORPH_OPEN, k) > 0
        if opened.sum() >= 0.5 * blob.mask.sum():
            body = opened
    ys, xs = np.nonzero(body)
    pts = np.stack([xs + blob.x0, ys + blob.y0], axis=1).astype(float)
    # EM on a regular subsample is as good and much cheaper; labels use every pixel.
    fit = pts[:: max(1, len(pts) // 1500)]
    k = len(agents)
    mu = np.array([[a[1], a[2]] for a in agents], float)
    cov = np.array([a[3] for a in agents], float)
    target = np.array([max(np.linalg.det(a[4]), 1e-6) for a in agents])
    logw = np.log(np.sqrt(target) / np.sqrt(target).sum())
    for _ in range(iterations):
        resp = _log_gauss(fit, mu, cov) + logw
        resp -= resp.max(axis=1, keepdims=True)
        r = np.exp(resp)
        r /= r.sum(axis=1, keepdims=True)
        for j in range(k):
            wsum = r[:, j].sum()
            if wsum < 3:
                continue
            mu[j] = (r[:, j : j + 1] * fit).sum(axis=0) / wsum
            d = fit - mu[j]
            c = (r[:, j : j + 1] * d).T @ d / wsum + 0.25 * np.eye(2)
            det = max(np.linalg.det(c), 1e-9)
            cov[j] = c * math.sqrt(target[j] / det)
    labels = np.argmax(_log_gauss(pts, mu, cov) + logw, axis=1)
    out = []
    for j, (slot, *_rest) in enumerate(agents):
        part = np.zeros_like(blob.mask)
        sel = labels == j
        part[ys[sel], xs[sel]] = True
        part = _largest_component(part)
        if part.any():
            out.append(Segment(blob.x0, blob.y0, part, blob_index, merged=True, owner=slot))
    # Pixels cut off from their agent's main part go to the touching neighbour.
    _reassign_orphans(blob, out)
    return out, list(cov)


def _log_gauss(pts: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(n_points, k) log densities of 2-D Gaussians."""
    out = np.empty((len(pts), len(mu)))
    for j in range(len(mu)):
        inv = np.linalg.inv(cov[j])
        d = pts - mu[j]
        maha = (
            inv[0, 0] * d[:, 0] ** 2 + 2 * inv[0, 1] * d[:, 0] * d[:, 1] + inv[1, 1] * d[:, 1] ** 2
        )
        out[:, j] = -0.5 * maha - 0.5 * math.log(max(np.linalg.det(cov[j]), 1e-12))
    return out


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return lab == best


def _reassign_orphans(blob: Blob, parts: list[Segment]) -> None:
    """Give blob pixels that no part kept to the part that grows into them first."""
    if not parts:
        return
    lab = np.zeros(blob.mask.shape, np.uint8)
    for i, p in enumerate(parts, start=1):
        lab[p.mask] = i
    orphan = blob.mask & (lab == 0)
    while orphan.any():  # each pass reaches one pixel further; stops when none is reached
        grown = cv2.dilate(lab, _KERNEL3)
        fill = orphan & (grown > 0)
        if not fill.any():
            break
        lab[fill] = grown[fill]
        orphan &= ~fill
    for i, p in enumerate(parts, start=1):
        p.mask = lab == i
        p.__post_init__()


def split_kmeans(blob: Blob, blob_index: int, k: int) -> list[Segment]:
    """Split a blob into ``k`` parts by k-means on its pixel coordinates (no seeds)."""
    ys, xs = np.nonzero(blob.mask)
    if k < 2 or len(xs) < k:
        return [Segment(blob.x0, blob.y0, blob.mask, blob_index)]
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.5)
    cv2.setRNGSeed(0)
    _, labels, _ = cv2.kmeans(pts, k, None, criteria, 3, cv2.KMEANS_PP_CENTERS)
    labels = labels.ravel()
    out = []
    for i in range(k):
        part = np.zeros_like(blob.mask)
        part[ys[labels == i], xs[labels == i]] = True
        if part.any():
            out.append(Segment(blob.x0, blob.y0, part, blob_index, merged=True, uncertain=True))
    return out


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
                    o.segment = _join(o.segment, seg)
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


def _join(a: Segment, b: Segment) -> Segment:
    x0, y0 = min(a.x0, b.x0), min(a.y0, b.y0)
    x1 = max(a.x0 + a.mask.shape[1], b.x0 + b.mask.shape[1])
    y1 = max(a.y0 + a.mask.shape[0], b.y0 + b.mask.shape[0])
    shape = (y1 - y0, x1 - x0)
    m = _place(a.mask, a.x0, a.y0, x0, y0, shape) | _place(b.mask, b.x0, b.y0, x0, y0, shape)
    return Segment(x0, y0, m, a.blob, merged=a.merged, uncertain=a.uncertain, owner=a.owner)


# ---------------------------------------------------------------------- relinking


def relink(
    cx: np.ndarray,
    cy: np.ndarray,
    features: np.ndarray,
    groups: np.ndarray,
    length: float,
    margin: float = 2.0,
    window: int = 25,
    motion_frames: int = 10,
) -> tuple[np.ndarray, list[tuple[int, tuple[int, ...]]]]:
    """Revisit identities after every episode in which agents shared a blob.

    Parameters
    ----------
    cx, cy
        (F, N) centroids per frame and slot (NaN where absent).
    features
        (F, N, D) appearance features (e.g. area, brightness, length; NaN where absent).
    groups
        (F, N) merged-blob index per frame and slot (-1 when the agent was alone).
    length
        Animal length in pixels (scale of the motion cue).
    margin
        The swapped reading must be cheaper by more than this to be applied.
    window
        Frames before and after an episode whose features are compared.
    motion_frames
        Episodes up to this long also use constant-velocity extrapolation.

    Returns
    -------
    mapping
        (F, N) int array: ``mapping[t, s]`` is the final slot (0-based) of provisional slot ``s``.
    swaps
        ``(frame, permutation)`` for each applied swap: from ``frame`` on, provisional slot
        ``s`` (after earlier swaps) becomes ``permutation[s]``. ``frame`` is the first after
        the episode, or the frame inside it where informative features place the swap.
    """
    n_frames, n = cx.shape
    mapping = np.tile(np.arange(n), (n_frames, 1))
    if n < 2 or n_frames == 0:
        return mapping, []
    cx, cy, features = cx.copy(), cy.copy(), features.copy()
    alone = groups < 0
    present = ~np.isnan(cx)
    # Motion over the drift lag: frames in which nothing moves (animals at rest, a held frame)
    # show no posture drift and repeat one between-agent difference, so they would make
    # any feature look informative (see _feature_scales).
    lag = max(1, min(window, n_frames - 1))
    moved = np.zeros((n_frames, n), bool)
    moved[lag:] = np.hypot(cx[lag:] - cx[:-lag], cy[lag:] - cy[:-lag]) >= _DRIFT_MOTION * length
    scale, informative = _feature_scales(features, alone & present, window, moved)
    use_features = bool(informative.any())
    if not use_features:
        log.info("relink: no feature tells the animals apart; motion only, short episodes")
    features = features[:, :, informative]
    scale = scale[informative]
    episodes = _episodes(groups)
    swaps: list[tuple[int, tuple[int, ...]]] = []
    for members, start, end in episodes:
        members = sorted(members)
        k = len(members)
        if end + 1 >= n_frames:
            continue
        pre = _window(alone, present, members, start - 1, -1, window)
        post = _window(alone, present, members, end + 1, +1, window)
        if pre is None or post is None:
            continue
        short = end - start + 1 <= motion_frames
        if not use_features and not short:
            continue  # nothing to decide by
        cost = np.zeros((k, k))
        if use_features:
            for a, sa in enumerate(members):
                fa = np.nanmedian(features[pre, sa], axis=0)
                for b, sb in enumerate(members):
                    fb = np.nanmedian(features[post, sb], axis=0)
                    cost[a, b] = float(np.nansum(np.abs(fa - fb) / scale))
        if short:
            gap = post[0] - pre[-1]
            for a, sa in enumerate(members):
                p = pre[-2:] if len(pre) >= 2 else pre
                vx = (cx[p[-1], sa] - cx[p[0], sa]) / max(1, p[-1] - p[0])
                vy = (cy[p[-1], sa] - cy[p[0], sa]) / max(1, p[-1] - p[0])
                ex, ey = cx[pre[-1], sa] + vx * gap, cy[pre[-1], sa] + vy * gap
                for b, sb in enumerate(members):
                    cost[a, b] += math.hypot(cx[post[0], sb] - ex, cy[post[0], sb] - ey) / length
        perm = _swap(cost, members, n, margin)
        if perm is None:
            continue
        t = end + 1
        if use_features:
            t = _swap_frame(features, pre, members, perm, start, end, scale)
        inv = np.argsort(perm)
        cx[t:] = cx[t:, inv]
        cy[t:] = cy[t:, inv]
        features[t:] = features[t:, inv]
        alone[t:] = alone[t:, inv]
        present[t:] = present[t:, inv]
        groups = groups.copy()
        groups[t:] = groups[t:, inv]
        mapping[t:] = np.asarray(perm)[mapping[t:]]
        swaps.append((t, tuple(perm)))
        log.info("relinked slots %s from frame %d", members, t)
    return mapping, swaps


def _swap_frame(
    features: np.ndarray,
    pre: np.ndarray,
    members: list[int],
    perm: list[int],
    start: int,
    end: int,
    scale: np.ndarray,
) -> int:
    """The frame inside an episode from which its slots are swapped by ``perm``.

    Features that tell the animals apart also tell, frame by frame, which part of a split
    blob is which. The swap is placed at the one change point that best fits those frames
    (before it the slots match the animals seen before the episode, from it on they match
    ``perm``); ``end + 1`` when the frames do not ask for an earlier one.
    """
    ref = {s: np.nanmedian(features[pre, s], axis=0) for s in members}
    keep, swap = [], []
    for t in range(start, end + 1):
        f = features[t]
        if np.isnan(f[members]).any():  # a member absent or unmeasured here
            keep.append(0.0)
            swap.append(0.0)
            continue
        keep.append(sum(float(np.sum(np.abs(ref[s] - f[s]) / scale)) for s in members))
        swap.append(sum(float(np.sum(np.abs(ref[perm[s]] - f[s]) / scale)) for s in members))
    # total cost of swapping from start + i: keep before, swap from there on
    keep_before = np.concatenate([[0.0], np.cumsum(keep)])
    swap_after = np.concatenate([np.cumsum(swap[::-1])[::-1], [0.0]])
    return start + int(np.argmin(keep_before + swap_after))


def _swap(cost: np.ndarray, members: list[int], n: int, margin: float) -> list[int] | None:
    """Slot permutation that a (pre, post) cost matrix asks for, or ``None`` to keep slots.

    Applied only when it is cheaper than keeping the slots by more than ``margin``.
    Post slot ``members[b]`` is really the agent of pre slot ``members[a]`` for each
    assigned pair ``(a, b)``.
    """
    rows, cols = linear_sum_assignment(cost)
    if np.array_equal(cols, np.arange(len(members))):
        return None
    if float(np.trace(cost)) - float(cost[rows, cols].sum()) <= margin:
        return None
    perm = list(range(n))
    for a, b in zip(rows, cols, strict=True):
        perm[members[b]] = members[a]
    return perm


_DRIFT_MOTION = 0.1
"""Animal lengths an agent must move over the drift lag for its drift to count."""


def _feature_scales(
    features: np.ndarray,
    alone: np.ndarray,
    lag: int,
    moved: np.ndarray | None = None,
    min_ratio: float = 8.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per feature: how much it drifts within one agent, and whether it tells agents apart.

    The drift is the robust spread of ``f(t + lag) - f(t)`` of one agent seen alone (posture
    and lighting change between the windows that :func:`relink` compares). A feature is
    informative when agents seen alone in the same frame differ by at least ``min_ratio``
    times that drift: black and white synthetic mice differ by 15-25 drifts in brightness.
    Same-looking animals differ by 1-3 in every feature, and matching them on features
    swapped them on posture noise (synthetic mice, 3 of 6 videos). The shared fly videos'
    male and female differ by about 5 in area and length, and a match on area made a wrong
    swap on fly_pair_3000, hence the high bar. Both statistics are unaffected by identity
    swaps of the provisional slots.

    ``moved`` (F, N), when given, says which agents moved enough since ``lag`` frames before:
    the drift counts those only, and the differences between agents only frames in which
    one of them moved. Animals at rest drift by noise alone, so a video that is mostly rest
    (resting flies held for 1500 frames, then 3000 frames of walking) made the area look
    informative and the relinker swapped the flies after a touch.
    """
    n_frames, n, dims = features.shape
    scale = np.ones(dims)
    informative = np.zeros(dims, bool)
    lag = max(1, min(lag, n_frames - 1))
    if moved is None:
        moved = np.ones((n_frames, n), bool)
    active = moved.any(axis=1)
    for d in range(dims):
        f = np.where(alone, features[:, :, d], np.nan)
        if n_frames > lag:
            within = np.where(moved[lag:], np.abs(f[lag:] - f[:-lag]), np.nan).ravel()
        else:
            within = np.array([])
        between = [np.abs(f[active, a] - f[active, b]) for a in range(n) for b in range(a + 1, n)]
        within = within[np.isfinite(within)]
        between = np.concatenate(between) if between else np.array([])
        between = between[np.isfinite(between)]
        if len(within) < 10 or len(between) < 10:
            continue
        scale[d] = max(1.4826 * float(np.median(within)), 1e-6)
        informative[d] = float(np.median(between)) >= min_ratio * scale[d]
    return scale, informative


def _episodes(groups: np.ndarray, max_gap: int = 2) -> list[tuple[set[int], int, int]]:
    """Maximal frame ranges in which a set of slots shared blobs (gaps up to ``max_gap``)."""
    open_eps: list[list] = []  # [members, start, last]
    done = []
    for t in range(groups.shape[0]):
        g = groups[t]
        sets: dict[int, set[int]] = {}
        for s, b in enumerate(g):
            if b >= 0:
                sets.setdefault(int(b), set()).add(s)
        for members in sets.values():
            if len(members) < 2:
                continue
            hit = [e for e in open_eps if e[0] & members]
            if hit:
                e = hit[0]
                for other in hit[1:]:
                    e[0] |= other[0]
                    e[1] = min(e[1], other[1])
                    open_eps.remove(other)
                e[0] |= members
                e[2] = t
            else:
                open_eps.append([set(members), t, t])
        for e in list(open_eps):
            if t - e[2] > max_gap:
                done.append((e[0], e[1], e[2]))
                open_eps.remove(e)
    done.extend((e[0], e[1], e[2]) for e in open_eps)
    return sorted(done, key=lambda e: e[1])


def _window(alone, present, members, t0, step, size) -> np.ndarray | None:
    """Up to ``size`` frames from ``t0`` in direction ``step`` where all ``members`` are alone."""
    n_frames = alone.shape[0]
    out = []
    t = t0
    while 0 <= t < n_frames and len(out) < size:
        ok = all(alone[t, s] and present[t, s] for s in members)
        if ok:
            out.append(t)
        elif out:
            break
        t += step
        if not out and abs(t - t0) > size:
            break
    if not out:
        return None
    return np.array(sorted(out))
