"""The behaviour schedule of the focal pair: which behaviour happens when.

Labels describe what agent 1 (the *actor*, like CalMS21's resident) does to agent 2 (the
*partner*): ``investigation`` (nose at the partner's head, flank or tail base), ``chase``
(following the fleeing partner at speed), ``attack`` (fast, erratic contact with the partner),
``mount`` (on the partner's back) and ``other`` for everything else. Other agents, and the
partner when it sniffs the actor, only ever produce ``other``: the classifier has to know
who does what, which is the point of identity-preserving keypoints.

A schedule is a semi-Markov chain of bouts: durations in seconds drawn log-uniformly from
:data:`BOUTS`, successors from :data:`TRANSITIONS`. The chain is resampled until the share
of frames of every label falls in its configured range (:data:`BOUTS` ``share``) and the
shares keep the CalMS21 order ``other > investigation > mount > attack``, so every video
of a reasonable length (about 30 s or more) shows every behaviour with realistic frequency.
The world's motion controller then makes the animals act out the schedule, so keypoint
motion, not the schedule, is what a classifier sees.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.labels import OTHER

logger = logging.getLogger(__name__)

BEHAVIOURS = ("investigation", "chase", "attack", "mount")
"""The labelled behaviours (besides ``other``), in the column order used downstream."""
LABELS = (*BEHAVIOURS, OTHER)


@dataclass(frozen=True)
class BoutSpec:
    """Duration range of one bout (seconds) and allowed share of a video's frames."""

    duration_s: tuple[float, float]
    share: tuple[float, float]


BOUTS: Mapping[str, BoutSpec] = {
    OTHER: BoutSpec(duration_s=(2.0, 12.0), share=(0.45, 0.85)),
    "investigation": BoutSpec(duration_s=(0.8, 4.0), share=(0.10, 0.40)),
    "mount": BoutSpec(duration_s=(1.0, 4.0), share=(0.02, 0.12)),
    "chase": BoutSpec(duration_s=(0.4, 2.0), share=(0.01, 0.09)),
    "attack": BoutSpec(duration_s=(0.3, 1.5), share=(0.005, 0.05)),
}
"""Bout durations and per-video share ranges. Expected shares of the chain: other ~0.65,
investigation ~0.24, mount ~0.05, chase ~0.04, attack ~0.02 (CalMS21 train: other 0.63,
investigation 0.28, mount 0.055, attack 0.028)."""

TRANSITIONS: Mapping[str, Mapping[str, float]] = {
    OTHER: {"investigation": 0.88, "chase": 0.12},
    "investigation": {OTHER: 0.60, "mount": 0.20, "chase": 0.12, "attack": 0.08},
    "chase": {"attack": 0.45, OTHER: 0.35, "investigation": 0.20},
    "attack": {OTHER: 0.70, "chase": 0.30},
    "mount": {OTHER: 0.55, "investigation": 0.45},
}
"""Successor probabilities: attacks come out of investigation or chase, mounts only out of
investigation (the actor is then at the partner's rear), and attacks end in separation or a
chase, as in resident-intruder assays."""

ORDER = (OTHER, "investigation", "mount", "attack")
"""Shares must decrease along this order in every accepted schedule."""

MAX_ATTEMPTS = 4000


@dataclass(frozen=True)
class Bout:
    """One behaviour bout covering frames ``start`` (inclusive) to ``stop`` (exclusive)."""

    label: str
    start: int
    stop: int

    @property
    def frames(self) -> int:
        """Length in frames."""
        return self.stop - self.start


def _duration(label: str, fps: float, rng: np.random.Generator) -> int:
    lo, hi = BOUTS[label].duration_s
    seconds = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    return max(1, round(seconds * fps))


def sample_chain(n_frames: int, fps: float, rng: np.random.Generator) -> list[Bout]:
    """One unconditioned draw of the semi-Markov chain, starting (as a trial does) in ``other``."""
    bouts: list[Bout] = []
    label = OTHER
    t = 0
    # The first bout is a partial one: the video starts part-way into the animals' day.
    first = max(1, round(rng.uniform(0.5, 3.0) * fps))
    while t < n_frames:
        length = first if not bouts else _duration(label, fps, rng)
        stop = min(n_frames, t + length)
        bouts.append(Bout(label, t, stop))
        t = stop
        succ = TRANSITIONS[label]
        names = list(succ)
        label = names[rng.choice(len(names), p=np.array([succ[n] for n in names]))]
    return bouts


def shares(bouts: Sequence[Bout], n_frames: int) -> dict[str, float]:
    """Fraction of frames per label (all labels of :data:`LABELS`, zeros included)."""
    out = dict.fromkeys(LABELS, 0.0)
    for b in bouts:
        out[b.label] += b.frames / n_frames
    return out


def violation(share: Mapping[str, float]) -> float:
    """How far label shares are from their ranges and order (0 means acceptable)."""
    v = 0.0
    for label, spec in BOUTS.items():
        lo, hi = spec.share
        s = share.get(label, 0.0)
        v += max(0.0, lo - s) + max(0.0, s - hi)
    for a, b in zip(ORDER, ORDER[1:], strict=False):
        v += max(0.0, share.get(b, 0.0) - share.get(a, 0.0) + 1e-9)
    return v


def plan_schedule(
    n_frames: int, fps: float, rng: np.random.Generator, agents: int = 2
) -> list[Bout]:
    """A bout schedule whose label shares fall in the configured ranges.

    Parameters
    ----------
    n_frames
        Frames of the video.
    fps
        Frame rate (durations are in seconds).
    rng
        Source of randomness (the schedule is a deterministic function of its state).
    agents
        With fewer than two agents there is no pair, and the whole video is ``other``.

    Returns
    -------
    Bouts covering ``0..n_frames`` without gaps. If no draw out of :data:`MAX_ATTEMPTS`
    meets the ranges (videos much shorter than 30 s), the closest draw is returned and a
    warning says so.
    """
    if agents < 2:
        return [Bout(OTHER, 0, n_frames)]
    best: list[Bout] | None = None
    best_v = math.inf
    for _ in range(MAX_ATTEMPTS):
        bouts = sample_chain(n_frames, fps, rng)
        v = violation(shares(bouts, n_frames))
        if v == 0.0:
            return bouts
        if v < best_v:
            best, best_v = bouts, v
    assert best is not None
    logger.warning(
        "%d frames at %.1f fps is too short for every behaviour to reach its configured share "
        "(closest schedule off by %.3f); use longer videos for balanced labels",
        n_frames,
        fps,
        best_v,
    )
    return best


def labels_per_frame(bouts: Sequence[Bout], n_frames: int) -> np.ndarray:
    """The label of every frame as an array of strings."""
    out = np.empty(n_frames, dtype=object)
    for b in bouts:
        out[b.start : b.stop] = b.label
    return out


def bouts_from_labels(labels: np.ndarray) -> list[Bout]:
    """The bouts of a per-frame label array (runs of equal labels), in order."""
    bouts: list[Bout] = []
    start = 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            bouts.append(Bout(str(labels[start]), start, t))
            start = t
    return bouts
