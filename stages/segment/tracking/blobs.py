"""Blob splitting: the candidate agent masks of a frame, cut from its foreground blobs.

A :class:`Segment` is one candidate agent mask: a whole blob, or a part of a blob shared by
several agents. The tracker (:mod:`stages.segment.tracking.tracker`) splits a shared blob
by EM on a Gaussian mixture started at the agents' predicted positions (:func:`split_gmm`,
the default) or by a watershed seeded with their predicted masks (:func:`split_seeded`);
a blob too large for one animal with no seeds is split by k-means on its pixel coordinates
(:func:`split_kmeans`, also the frame-by-frame pass's split). A fragment is joined to an
agent's segment by :func:`join_segments`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stages.segment.background import Blob, area_centroid, as_u8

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


def join_segments(a: Segment, b: Segment) -> Segment:
    """One segment of ``a`` and a fragment ``b`` of it (``a``'s blob, flags and owner)."""
    x0, y0 = min(a.x0, b.x0), min(a.y0, b.y0)
    x1 = max(a.x0 + a.mask.shape[1], b.x0 + b.mask.shape[1])
    y1 = max(a.y0 + a.mask.shape[0], b.y0 + b.mask.shape[0])
    shape = (y1 - y0, x1 - x0)
    m = _place(a.mask, a.x0, a.y0, x0, y0, shape) | _place(b.mask, b.x0, b.y0, x0, y0, shape)
    return Segment(x0, y0, m, a.blob, merged=a.merged, uncertain=a.uncertain, owner=a.owner)
