"""The relinker of ``method: background``: identities re-checked after agents share a blob.

After the tracking pass, :func:`relink` revisits every episode in which agents shared a blob
(:func:`_episodes`): when they separate, it compares each agent's appearance (area,
brightness, length; only the features that tell the animals apart, :func:`_feature_scales`)
and motion in its own frames alone before and after (:func:`_window`), and swaps identities
when the swapped reading is clearly cheaper (:func:`_decide`, placed in the episode by
:func:`_swap_frame`). An episode that no cue decides either way (same-look animals in a long
merge, or no frame alone to compare) keeps its slots and is returned as doubtful, for the
``UNCERTAIN`` flag.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.optimize import linear_sum_assignment

# The package's name, which the relinker's log lines have always carried (the CLI prints it).
log = logging.getLogger(__package__)


def relink(
    cx: np.ndarray,
    cy: np.ndarray,
    features: np.ndarray,
    groups: np.ndarray,
    length: float,
    margin: float = 2.0,
    window: int = 25,
    motion_frames: int = 10,
    still_margin: float = 0.5,
    areas: np.ndarray | None = None,
    still_area: float = 0.6,
) -> tuple[np.ndarray, list[tuple[int, tuple[int, ...]]], np.ndarray]:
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
    still_margin
        Longer episodes that no feature decides keep their slots without doubt when the
        members come out where they went in: every other reading moves them further, by more
        than this many animal lengths in all (animals resting or huddling in contact). This
        only confirms the slots; it never swaps them.
    areas
        (F, N) mask areas per frame and slot (read where ``cx`` is not NaN), for
        ``still_area``.
    still_area
        Stillness does not confirm an episode in which a member's part shrank under this
        share of its median area alone before it: an animal mostly hidden under another is
        where same-look animals trade places unseen, then come out where the other went in
        (a huddle of two synthetic mice, swapped in its frame where one showed 49% of its
        body, came out with each slot within 0.9 lengths of its entry and was confirmed).

    Returns
    -------
    mapping
        (F, N) int array: ``mapping[t, s]`` is the final slot (0-based) of provisional slot ``s``.
    swaps
        ``(frame, permutation)`` for each applied swap: from ``frame`` on, provisional slot
        ``s`` (after earlier swaps) becomes ``permutation[s]``. ``frame`` is the first after
        the episode, or the frame inside it where informative features place the swap.
    doubtful
        (F, N) bool, in provisional slots: the frames of episodes that no cue decided (neither
        swapping nor keeping their slots beat the other reading by ``margin``), through the
        first frame after each, for the members of each; their slots are kept.
    """
    n_frames, n = cx.shape
    mapping = np.tile(np.arange(n), (n_frames, 1))
    doubtful = np.zeros((n_frames, n), bool)
    if n < 2 or n_frames == 0:
        return mapping, [], doubtful
    cx, cy = cx.copy(), cy.copy()  # swapped in place below; the caller's stay as they were
    alone = groups < 0
    present = ~np.isnan(cx)
    # A float copy (swapped in place below), NaN where absent.
    areas = np.where(present, np.nan if areas is None else areas, np.nan)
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
    features = features[:, :, informative]  # a copy (boolean index), swapped in place below
    scale = scale[informative]
    episodes = _episodes(groups)
    swaps: list[tuple[int, tuple[int, ...]]] = []
    for members, start, end in episodes:
        members = sorted(members)
        k = len(members)
        if not any((alone[:start, s] & present[:start, s]).any() for s in members):
            continue  # merged from the first sight: the slots are born here
        pre = [_window(alone, present, [s], start - 1, -1, window) for s in members]
        if end + 1 >= n_frames:  # never apart again: only stillness can confirm the slots
            last = n_frames - 1
            if (
                any(w is None for w in pre)
                or _hidden(areas, members, pre, start, n_frames, still_area)
                or not _still(cx, cy, members, pre, last, length, still_margin)
            ):
                doubtful[start:, members] = True
            continue
        post = [_window(alone, present, [s], end + 1, +1, window) for s in members]
        short = end - start + 1 <= motion_frames
        if any(w is None for w in pre + post):
            doubtful[start : end + 2, members] = True  # nothing to compare with
            continue
        if not (use_features or short):
            first = [w[0] for w in post]
            if _hidden(areas, members, pre, start, end + 1, still_area) or not _still(
                cx, cy, members, pre, first, length, still_margin
            ):
                doubtful[start : end + 2, members] = True  # nothing to decide by
            continue
        cost = np.zeros((k, k))
        if use_features:
            for a, sa in enumerate(members):
                fa = np.nanmedian(features[pre[a], sa], axis=0)
                for b, sb in enumerate(members):
                    fb = np.nanmedian(features[post[b], sb], axis=0)
                    cost[a, b] = float(np.nansum(np.abs(fa - fb) / scale))
        if short:
            for a, sa in enumerate(members):
                p = pre[a][-2:]
                vx = (cx[p[-1], sa] - cx[p[0], sa]) / max(1, p[-1] - p[0])
                vy = (cy[p[-1], sa] - cy[p[0], sa]) / max(1, p[-1] - p[0])
                for b, sb in enumerate(members):
                    gap = post[b][0] - p[-1]
                    ex, ey = cx[p[-1], sa] + vx * gap, cy[p[-1], sa] + vy * gap
                    cost[a, b] += (
                        math.hypot(cx[post[b][0], sb] - ex, cy[post[b][0], sb] - ey) / length
                    )
        perm, decided = _decide(cost, members, n, margin)
        if not decided:
            doubtful[start : end + 2, members] = True
        if perm is None:
            continue
        t = end + 1
        if use_features:
            t = _swap_frame(features, pre, members, perm, start, end, scale)
        inv = np.argsort(perm)
        cx[t:] = cx[t:, inv]
        cy[t:] = cy[t:, inv]
        features[t:] = features[t:, inv]
        areas[t:] = areas[t:, inv]
        alone[t:] = alone[t:, inv]
        present[t:] = present[t:, inv]
        doubtful[t:] = doubtful[t:, inv]
        groups = groups.copy()
        groups[t:] = groups[t:, inv]
        mapping[t:] = np.asarray(perm)[mapping[t:]]
        swaps.append((t, tuple(perm)))
        log.info("relinked slots %s from frame %d", members, t)
    return mapping, swaps, doubtful


def _swap_frame(
    features: np.ndarray,
    pre: list[np.ndarray],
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
    ref = {s: np.nanmedian(features[w, s], axis=0) for s, w in zip(members, pre, strict=True)}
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


def _still(
    cx: np.ndarray,
    cy: np.ndarray,
    members: list[int],
    pre: list[np.ndarray],
    post,
    length: float,
    margin: float,
) -> bool:
    """Whether the members come out of an episode where they went in (see ``still_margin``).

    ``post`` is the frame after the episode of each member (a list) or one frame for all.
    """
    k = len(members)
    post = [post] * k if np.isscalar(post) else post
    cost = np.empty((k, k))
    for a, sa in enumerate(members):
        x, y = cx[pre[a][-1], sa], cy[pre[a][-1], sa]
        for b, sb in enumerate(members):
            cost[a, b] = math.hypot(cx[post[b], sb] - x, cy[post[b], sb] - y) / length
    if np.isnan(cost).any():
        return False
    perm, decided = _decide(cost, members, max(members) + 1, margin)
    return perm is None and decided


def _hidden(
    areas: np.ndarray,
    members: list[int],
    pre: list[np.ndarray],
    start: int,
    stop: int,
    share: float,
) -> bool:
    """Whether a member's area fell under ``share`` of its median alone (``pre``) in the episode."""
    for s, w in zip(members, pre, strict=True):
        inside = areas[start:stop, s]
        inside = inside[np.isfinite(inside)]
        if inside.size and inside.min() < share * np.nanmedian(areas[w, s]):
            return True
    return False


def _decide(
    cost: np.ndarray, members: list[int], n: int, margin: float
) -> tuple[list[int] | None, bool]:
    """Slot permutation that a (pre, post) cost matrix asks for, and whether it decides.

    Post slot ``members[b]`` is really the agent of pre slot ``members[a]`` for each assigned
    pair ``(a, b)``. A permutation is returned (else ``None``: keep the slots) when it is
    cheaper than keeping the slots by more than ``margin``; the matrix decides when the
    cheapest reading beats every other one, the kept slots included, by more than ``margin``.

    Returns
    -------
    perm
        The permutation of all ``n`` slots, or ``None``.
    decided
        ``False`` when some other reading costs within ``margin`` of the cheapest.
    """
    rows, cols = linear_sum_assignment(cost)
    keep = float(np.trace(cost))
    if not np.array_equal(cols, np.arange(len(members))):
        if keep - float(cost[rows, cols].sum()) <= margin:
            return None, False
        perm = list(range(n))
        for a, b in zip(rows, cols, strict=True):
            perm[members[b]] = members[a]
        return perm, True
    # Keeping is cheapest: the next best reading leaves out at least one kept pair.
    runner_up = math.inf
    for a in range(len(members)):
        c = cost.copy()
        c[a, a] = 1e12
        r, cc = linear_sum_assignment(c)
        runner_up = min(runner_up, float(c[r, cc].sum()))
    return None, runner_up - keep > margin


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
