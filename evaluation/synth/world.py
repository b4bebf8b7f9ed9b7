"""One synthetic video: motion simulated from the behaviour schedule, rendered on demand.

:class:`World` simulates every agent's pose for the whole video when it is built (cheap:
a few floats per agent and frame) and renders frames lazily in :meth:`World.frames`, so a
long or large video never sits in memory. Every random draw comes from a generator seeded
by ``(seed, video index, purpose[, frame])``: the same config gives the same poses, and
frame ``i`` renders identically whether or not frames before it were rendered.

Motion follows the schedule (:mod:`evaluation.synth.behaviour`) through per-agent modes:

========================  =========================================================
label (agent 1's act)     what the agents do
========================  =========================================================
other                     each agent explores, rests, grooms, sniffs another agent
                          (a non-actor's sniffing stays ``other``), or walks out of
                          view (``leave_fov``); before an interaction the actor walks
                          up to the partner (approach, still ``other``)
investigation             actor keeps its nose at the partner's head, flank or tail
                          base with small sniffing head movements; partner idles
chase                     partner flees at speed, actor follows close behind
attack                    actor lunges at random points of the partner's body with
                          fast erratic turns; partner jerks about; they overlap and
                          swap which one is on top
mount                     actor climbs onto the partner's back, aligned with it,
                          with thrusting; partner walks slowly underneath
========================  =========================================================

Two opt-in behaviours (:class:`evaluation.synth.config.SynthConfig` ``huddle_s`` and
``rest``) make footage a background model finds hard: a *huddle*, in which every animal walks
to one spot and stays pressed against the others (labelled ``other``), and *resting* thirds of
the video, in which every animal holds its pose exactly while the motion that would have come
next is delayed until the rest ends.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from evaluation.synth.behaviour import (
    OTHER,
    Bout,
    bouts_from_labels,
    labels_per_frame,
    plan_schedule,
)
from evaluation.synth.bodies import POSE_FIELDS, Body, F, coats, make_body
from evaluation.synth.config import SynthConfig
from evaluation.synth.render import Camera, make_background, wall_width

MODES = (
    "explore", "rest", "groom", "sniff", "approach", "investigate", "idle",
    "chase", "flee", "attack", "defend", "mount", "mounted", "leave", "huddle",
)  # fmt: skip
M = {name: i for i, name in enumerate(MODES)}

ACTOR, PARTNER = 0, 1

# Stream ids of the seeded generators (seed, video, stream[, frame]).
_SCHEDULE, _MOTION, _BACKGROUND, _CAMERA, _FRAME = 1, 2, 3, 4, 5

_WING_REST = 0.3  # folded wings form a narrow V over the abdomen (radians from the axis)
# Clearance between two agents' body axes at their closest points, as a fraction of the sum
# of the bodies' half widths there (see _half_width): animals passing by just touch; during
# contact (sniffing, investigation) they press into each other a little, the nose reaching
# over the partner's flank or rump; in an attack they tussle and overlap more; a mount puts
# one on the other's back. Fat mid-bodies keep apart while noses and rumps can meet.
_CLEAR_DEFAULT, _CLEAR_CONTACT, _CLEAR_ATTACK = 0.95, 0.7, 0.45


def _half_width(s: np.ndarray) -> np.ndarray:
    """Typical half width (body lengths) at axis position ``s`` (-0.5 rear .. 0.5 front)."""
    return 0.17 * np.sqrt(np.clip(1.0 - (2.0 * s) ** 2, 0.0, 1.0)) + 0.03


class SynthFrame(NamedTuple):
    """One rendered frame and its exact ground truth."""

    index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    label_map: np.ndarray  # (H, W) uint8: 0 background, n = agent slot n (top-most agent wins)
    keypoints: np.ndarray  # (N, K, 2) float32 pixel coordinates (may lie outside the frame)
    visible: np.ndarray  # (N, K) bool: inside the frame and not covered by another agent


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-9)


def _segment_closest(p1, q1, p2, q2):
    """Closest points between segments p1-q1 and p2-q2 (arrays of shape (..., 2))."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    s = np.where(denom > 1e-9, np.clip((b * f - c * e) / np.maximum(denom, 1e-9), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-9)
    s = np.where(
        t < 0,
        np.clip(-c / np.maximum(a, 1e-9), 0, 1),
        np.where(t > 1, np.clip((b - c) / np.maximum(a, 1e-9), 0, 1), s),
    )
    t = np.clip(t, 0, 1)
    return p1 + d1 * s[..., None], p2 + d2 * t[..., None]


class _Mind:
    """Per-agent controller memory (sub-mode, targets, timers)."""

    def __init__(self) -> None:
        self.sub = "rest"
        self.sub_until = 0
        self.target = np.zeros(2)
        self.v_pref = 0.0
        self.other = -1
        self.spot = (0.0, 0.0)
        self.spot_until = 0
        self.jitter_until = 0
        self.offset = (0.0, 0.0)
        self.burst = 0.0
        self.approaching = False
        self.idle_walk = False
        self.wing_side = 1.0
        self.wing_until = 0
        self.on_top = True


class World:
    """One synthetic video of ``cfg`` (video number ``video_index``).

    Attributes
    ----------
    video_id, split : str
    n_frames, width, height, agents : int
    fps : float
    body : Body
        The body model (``body.length`` is the body length in pixels).
    keypoint_names : tuple of str
    schedule : list of Bout
        The behaviour bouts of the focal pair (agent 1 acting on agent 2).
    labels : ndarray of str, shape (n_frames,)
    poses : ndarray, shape (n_frames, agents, len(POSE_FIELDS)), float32
    modes : ndarray, shape (n_frames, agents), int8
        Index into :data:`MODES` of what each agent was doing.
    draw_order : ndarray, shape (n_frames, agents), int16
        Agent indices (0-based) from bottom to top.
    keypoints : ndarray, shape (n_frames, agents, K, 2), float32
    resting : ndarray, shape (n_frames,), bool
        Frames of a ``rest`` third (every agent holds its pose).
    huddle : tuple of int or None
        ``(start, stop)`` frames of the huddle (``huddle_s``) in the simulation's time,
        before the rests delay it (:attr:`modes` says where it is in the video).
    """

    def __init__(self, cfg: SynthConfig, video_index: int = 0):
        self.cfg = cfg
        self.video_index = video_index
        self.video_id = cfg.video_id(video_index)
        self.split = cfg.split(video_index)
        self.n_frames, self.width, self.height = cfg.frames, cfg.width, cfg.height
        self.agents, self.fps = cfg.agents, float(cfg.fps)
        self.body: Body = make_body(cfg.body, cfg.body_length_px)
        self.keypoint_names = self.body.keypoints
        self.coats = coats(cfg.body, cfg.appearance, cfg.agents)
        self.schedule: list[Bout] = plan_schedule(
            cfg.frames, self.fps, self._rng(_SCHEDULE), cfg.agents
        )
        self.labels = labels_per_frame(self.schedule, cfg.frames)
        self.huddle: tuple[int, int] | None = None
        if cfg.huddle_s > 0:
            length = round(cfg.huddle_s * self.fps)
            # in the middle of the motion that is shown: rests delay it (see _rest)
            shown = cfg.frames - len(cfg.rest) * (cfg.frames // 3)
            start = max(0, (shown - length) // 2)
            self.huddle = (start, min(cfg.frames, start + length))
            self.labels[start : self.huddle[1]] = OTHER  # no pair behaviour in a huddle
            self.schedule = bouts_from_labels(self.labels)
        self.walls = not cfg.leave_fov
        self.poses, self.modes, self.draw_order = _Simulation(self).run()
        self.resting = np.zeros(cfg.frames, bool)
        if cfg.rest:
            self._rest(cfg.rest)
        self.keypoints = self.body.keypoints_xy(self.poses).astype(np.float32)
        self._background: np.ndarray | None = None
        self._camera: Camera | None = None

    def _rest(self, parts: tuple[str, ...]) -> None:
        """Hold every agent still in the ``parts`` thirds; the motion after each resumes late.

        A rest starts in an ``other`` frame (moved back from the third's start when needed,
        and an ``end`` rest then lasts to the end), so a held pose is never labelled with a
        pair behaviour it is not doing.
        """
        n = self.n_frames
        third = n // 3
        wanted = {"start": (0, third), "middle": (third, third), "end": (n - third, n)}
        src = np.empty(n, np.int64)
        held = np.zeros(n, bool)
        t = sim = 0
        for part in sorted(parts, key=lambda p: wanted[p][0]):
            start, length = wanted[part]
            if start < t:
                continue  # an earlier rest already reaches into this third
            while start > t and self.labels[sim + start - t] != OTHER:
                start -= 1  # the held pose must be an ``other`` one
            if part == "end":
                length = n - start
            src[t:start] = np.arange(sim, sim + start - t)
            sim += start - t
            stop = min(n, start + length)
            src[start:stop], held[start:stop] = sim, True
            t = stop
        src[t:] = np.arange(sim, sim + n - t)
        self.poses = self.poses[src]
        self.draw_order = self.draw_order[src]
        self.modes = self.modes[src]
        self.modes[held] = M["rest"]
        self.labels = self.labels[src]
        self.labels[held] = OTHER
        self.schedule = bouts_from_labels(self.labels)
        self.resting = held

    def _rng(self, stream: int, *more: int) -> np.random.Generator:
        return np.random.default_rng([self.cfg.seed, self.video_index, stream, *more])

    @property
    def background(self) -> np.ndarray:
        """The static arena floor (RGB uint8), made on first use."""
        if self._background is None:
            self._background = make_background(
                self.width, self.height, self.cfg.body, self.walls, self._rng(_BACKGROUND)
            )
        return self._background

    @property
    def camera(self) -> Camera:
        """Lighting, blur and noise model, made on first use."""
        if self._camera is None:
            self._camera = Camera(
                self.width, self.height, self.fps, self.cfg.noise, self.cfg.blur, self._rng(_CAMERA)
            )
        return self._camera

    def render(self, frame: int) -> SynthFrame:
        """Render frame ``frame`` with its label map, keypoints and visibility."""
        if not 0 <= frame < self.n_frames:
            raise IndexError(f"{self.video_id}: frame {frame} out of range 0..{self.n_frames - 1}")
        scene = self.background.copy()
        label_map = np.zeros((self.height, self.width), np.uint8)
        for a in self.draw_order[frame]:
            self.body.draw(scene, label_map, self.poses[frame, a], self.coats[a], int(a) + 1)
        rgb = self.camera.expose(scene, frame, self._rng(_FRAME, frame))
        kp = self.keypoints[frame]
        px = np.floor(kp + 0.5).astype(np.int64)
        inside = (
            (px[..., 0] >= 0)
            & (px[..., 0] < self.width)
            & (px[..., 1] >= 0)
            & (px[..., 1] < self.height)
        )
        under = np.zeros(inside.shape, np.uint8)
        under[inside] = label_map[px[inside][:, 1], px[inside][:, 0]]
        own = np.arange(1, self.agents + 1, dtype=np.uint8)[:, None]
        visible = inside & ((under == 0) | (under == own))
        return SynthFrame(frame, rgb, label_map, kp, visible)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[SynthFrame]:
        """Render frames ``start..stop-1`` one at a time."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        for i in range(start, stop):
            yield self.render(i)


class _Simulation:
    """The motion controller: turns the schedule into per-frame poses."""

    def __init__(self, world: World):
        self.w = world
        self.rng = world._rng(_MOTION)
        self.n = world.agents
        self.L = world.body.length
        self.dt = 1.0 / world.fps
        self.fly = world.cfg.body == "fly"
        ww = wall_width(world.width, world.height) if world.walls else 0
        self.box = np.array([ww, ww, world.width - ww, world.height - ww], float)
        pad = 0.7 * self.L
        self.inner = self.box + np.array([pad, pad, -pad, -pad])
        self.bout_at = np.zeros(world.n_frames, np.int32)
        for k, b in enumerate(world.schedule):
            self.bout_at[b.start : b.stop] = k
        self.leaves = self._plan_leaves() if world.cfg.leave_fov else []
        self.huddle_spot = np.zeros(2)

    # -- planning helpers

    def _plan_leaves(self) -> list[tuple[int, int, int]]:
        """(agent, start, stop) windows in which an agent walks out of view and stays out."""
        fps = self.w.fps
        out = []
        for b in self.w.schedule:
            if b.label != OTHER or b.frames < 7.0 * fps:
                continue
            if self.rng.random() > 0.7 and out:
                continue
            start = b.start + round(0.3 * fps)
            length = self.rng.uniform(4.0, min(b.frames / fps - 4.3, 10.0))
            out.append((int(self.rng.integers(self.n)), start, start + round(length * fps)))
        return out

    def _point(self, pose: np.ndarray, s: float, lat: float) -> np.ndarray:
        """A body-frame point (body lengths along / left of the axis) of a pose, in pixels."""
        th = pose[F["heading"]]
        fwd = np.array([math.cos(th), math.sin(th)])
        left = np.array([math.sin(th), -math.cos(th)])
        return pose[[F["x"], F["y"]]] + self.L * (s * fwd + lat * left)

    def _nose(self, pose: np.ndarray) -> np.ndarray:
        return self._point(pose, 0.5, 0.0)

    def _random_spot(self, before_mount: bool) -> tuple[float, float]:
        if before_mount:
            return (-0.55, 0.0)
        r = self.rng.random()
        if r < 0.45:
            return (-0.55, 0.0)  # anogenital
        if r < 0.75:
            return (0.55, 0.0)  # nose to nose
        return (self.rng.uniform(-0.2, 0.2), float(self.rng.choice([-0.17, 0.17])))  # flank

    def _random_target(self) -> np.ndarray:
        lo, hi = self.inner[:2], self.inner[2:]
        return self.rng.uniform(lo, np.maximum(hi, lo + 1))

    def _in_view(self, pose: np.ndarray) -> bool:
        x, y = pose[F["x"]], pose[F["y"]]
        return 0 <= x < self.w.width and 0 <= y < self.w.height

    # -- the loop

    def run(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, T, L = self.n, self.w.n_frames, self.L
        pose = np.zeros((n, len(POSE_FIELDS)))
        placed: list[np.ndarray] = []
        for i in range(n):
            for _ in range(200):  # non-overlapping start positions where possible
                p = self._random_target()
                if all(np.linalg.norm(p - q) > 1.1 * L for q in placed):
                    break
            placed.append(p)
            pose[i, F["x"]], pose[i, F["y"]] = p
            pose[i, F["heading"]] = self.rng.uniform(-np.pi, np.pi)
            pose[i, F["tail_phase"]] = self.rng.uniform(0, 2 * np.pi)
            pose[i, F["wing_l"]] = pose[i, F["wing_r"]] = _WING_REST
        self.v = np.zeros(n)
        self.om = np.zeros(n)
        self.minds = [_Mind() for _ in range(n)]
        self.priority = self.rng.permutation(n).astype(float)
        poses = np.zeros((T, n, len(POSE_FIELDS)), np.float32)
        modes = np.zeros((T, n), np.int8)
        order = np.zeros((T, n), np.int16)
        for t in range(T):
            mode = self._modes(t, pose)
            self._step(t, pose, mode)
            poses[t] = pose
            modes[t] = [M[m] for m in mode]
            order[t] = np.argsort(self._priority(t, mode), kind="stable")
        return poses, modes, order

    def _priority(self, t: int, mode: list[str]) -> np.ndarray:
        prio = self.priority.copy()
        if self.n >= 2:
            if mode[ACTOR] == "mount":
                prio[ACTOR] = self.n + 1.0
            elif mode[ACTOR] == "attack":
                mind = self.minds[ACTOR]
                if self.rng.random() < 0.12:
                    mind.on_top = not mind.on_top  # the tussle: who is on top keeps changing
                prio[ACTOR if mind.on_top else PARTNER] = self.n + 1.0
        return prio

    def _modes(self, t: int, pose: np.ndarray) -> list[str]:
        """What every agent does in frame ``t`` (and set up their targets)."""
        w = self.w
        k = self.bout_at[t]
        bout = w.schedule[k]
        nxt = w.schedule[k + 1] if k + 1 < len(w.schedule) else None
        if w.huddle is not None and w.huddle[0] <= t < w.huddle[1]:
            if t == w.huddle[0]:  # where the animals are, on average (inside the arena)
                seen = [p[:2] for p in pose if self._in_view(p)] or [pose[0, :2]]
                self.huddle_spot = np.clip(np.mean(seen, axis=0), self.inner[:2], self.inner[2:])
            for mind in self.minds:
                mind.sub_until = t  # pick a new sub-mode once the huddle is over
            return ["huddle"] * self.n
        out = []
        for i in range(self.n):
            mind = self.minds[i]
            leave = next(((s, e) for a, s, e in self.leaves if a == i and s <= t < e + 1), None)
            if self.n >= 2 and i in (ACTOR, PARTNER) and bout.label != OTHER:
                out.append(self._focal_mode(i, t, bout, nxt, pose))
                continue
            if leave is not None:
                out.append(self._leave(i, t, leave, pose))
                continue
            if (
                i == ACTOR
                and self.n >= 2
                and nxt is not None
                and self._should_approach(t, bout, nxt, pose)
            ):
                out.append("approach")
                continue
            if t >= mind.sub_until or (mind.sub == "sniff" and not self._in_view(pose[mind.other])):
                self._pick_sub(i, t, pose)
            out.append(mind.sub)
        return out

    def _leave(self, i: int, t: int, window: tuple[int, int], pose: np.ndarray) -> str:
        mind, (start, stop) = self.minds[i], window
        W, H, L = self.w.width, self.w.height, self.L
        if t == start:
            x, y = pose[i, F["x"]], pose[i, F["y"]]
            edges = [x, y, W - x, H - y]
            e = int(np.argmin(edges))
            out = 1.7 * L
            mind.target = np.array([[-out, y], [x, -out], [W + out, y], [x, H + out]][e])
            mind.v_pref = 1.6 * L
        if t == stop:
            # walk back in, at a point near where it left
            tgt = np.clip(mind.target, self.inner[:2], self.inner[2:])
            mind.sub, mind.sub_until, mind.target = "explore", t + round(3.0 * self.w.fps), tgt
            mind.v_pref = 1.4 * L
            return "explore"
        return "leave"

    def _should_approach(self, t: int, bout: Bout, nxt: Bout, pose: np.ndarray) -> bool:
        mind = self.minds[ACTOR]
        if bout.label != OTHER or nxt.label not in ("investigation", "chase"):
            mind.approaching = False
            return False
        if t == bout.start:
            mind.approaching = False
            mind.spot = self._random_spot(before_mount=False)
        if mind.approaching:
            return True
        dist = np.linalg.norm(self._nose(pose[ACTOR]) - self._point(pose[PARTNER], *mind.spot))
        left_s = (nxt.start - t) / self.w.fps
        if left_s * 1.3 * self.L < dist + 0.3 * self.L:
            mind.approaching = True
        return mind.approaching

    def _pick_sub(self, i: int, t: int, pose: np.ndarray) -> None:
        mind, rng, fps = self.minds[i], self.rng, self.w.fps
        options = ["explore", "rest", "groom"]
        weights = [0.55, 0.25, 0.2]
        others = [j for j in range(self.n) if j != i and self._in_view(pose[j])]
        if i != ACTOR and others:
            options.append("sniff")
            weights.append(0.18)
        p = np.array(weights) / sum(weights)
        sub = options[rng.choice(len(options), p=p)]
        durations = {
            "explore": (1.5, 5.0),
            "rest": (1.0, 4.0),
            "groom": (1.0, 3.0),
            "sniff": (0.8, 2.5),
        }
        lo, hi = durations[sub]
        mind.sub, mind.sub_until = sub, t + max(1, round(rng.uniform(lo, hi) * fps))
        if sub == "explore":
            mind.target, mind.v_pref = self._random_target(), rng.uniform(0.5, 1.3) * self.L
        elif sub == "sniff":
            mind.other = ACTOR if i == PARTNER and ACTOR in others else int(rng.choice(others))
            mind.spot = self._random_spot(before_mount=False)
        elif sub == "groom":
            mind.wing_side = float(rng.choice([-1.0, 1.0]))

    def _focal_mode(self, i: int, t: int, bout: Bout, nxt: Bout | None, pose: np.ndarray) -> str:
        mind, rng, L, fps = self.minds[i], self.rng, self.L, self.w.fps
        lab, first = bout.label, t == bout.start
        if i == ACTOR:
            if lab == "investigation":
                if first or t >= mind.spot_until:
                    before_mount = nxt is not None and nxt.label == "mount"
                    if not first or not mind.approaching:
                        mind.spot = self._random_spot(before_mount)
                    elif before_mount:
                        mind.spot = (-0.55, 0.0)
                    mind.spot_until = t + round(rng.uniform(1.0, 2.5) * fps)
                    mind.approaching = False
                return "investigate"
            if lab == "attack" and (first or t >= mind.jitter_until):
                mind.offset = (rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3))
                mind.burst = rng.uniform(1.0, 5.0) * L  # lunges and checks
                mind.jitter_until = t + int(rng.integers(2, 6))
            return {"chase": "chase", "attack": "attack", "mount": "mount"}[lab]
        # the partner
        mind.sub_until = t  # re-pick a sub-mode once the bout is over
        if lab == "investigation":
            if first:
                mind.idle_walk = rng.random() < 0.4
                mind.target = pose[i, :2] + _unit(rng.standard_normal(2)) * 2 * L
            return "idle"
        if lab == "chase":
            if first or np.linalg.norm(pose[i, :2] - mind.target) < 0.7 * L:
                cands = [self._random_target() for _ in range(8)]
                far = [np.linalg.norm(c - pose[ACTOR, :2]) for c in cands]
                mind.target = cands[int(np.argmax(far))]
            return "flee"
        if lab == "attack":
            if first or t >= mind.jitter_until:
                mind.target = pose[i, :2] + _unit(rng.standard_normal(2)) * 0.7 * L
                mind.burst = rng.uniform(0.0, 2.5) * L
                mind.jitter_until = t + int(rng.integers(4, 9))
            return "defend"
        return "mounted"

    # -- dynamics

    def _step(self, t: int, pose: np.ndarray, mode: list[str]) -> None:
        n, L, dt, rng = self.n, self.L, self.dt, self.rng
        tgt = np.full((n, 2), np.nan)
        face = np.full((n, 2), np.nan)
        v_des = np.zeros(n)
        arrive = np.ones(n, bool)
        om_noise = np.full(n, 0.6)
        om_max = np.full(n, 7.0)
        acc = np.full(n, 6.0 * L)
        slow_turns = np.full(n, 0.1)  # speed factor floor while turning hard
        yaw_tgt = np.zeros(n)
        bend_add = np.zeros(n)
        wings = np.full((n, 2), _WING_REST)
        lock: dict[int, tuple[np.ndarray, float]] = {}
        time_s = t * dt
        for i in range(n):
            m, mind, p = mode[i], self.minds[i], pose[i]
            if m in ("explore", "leave"):
                if m == "explore" and np.linalg.norm(p[:2] - mind.target) < 0.25 * L:
                    mind.target = self._random_target()
                tgt[i], v_des[i] = mind.target, mind.v_pref
                yaw_tgt[i] = 0.25 * math.sin(2 * math.pi * 0.7 * time_s + i)
            elif m == "rest":
                yaw_tgt[i] = 0.45 * math.sin(2 * math.pi * 0.35 * time_s + 2 * i)
            elif m == "groom":
                side = mind.wing_side
                bend_add[i] = side * (0.8 + 0.15 * math.sin(2 * math.pi * 3.0 * time_s))
                yaw_tgt[i] = side * 0.6
                om_noise[i] = 0.2
            elif m in ("sniff", "investigate", "approach"):
                j = mind.other if m == "sniff" else PARTNER
                spot = self._point(pose[j], *mind.spot)
                nose = self._nose(p)
                to_spot = spot - p[:2]
                tgt[i] = spot - 0.5 * L * _unit(to_spot)
                face[i] = spot
                if m == "approach":
                    left_s = max((self.w.schedule[self.bout_at[t] + 1].start - t) * dt, 0.25)
                    v_des[i] = np.clip(np.linalg.norm(nose - spot) / left_s, 0.8 * L, 3.0 * L)
                else:
                    v_des[i] = 1.0 * L
                rel = math.atan2(spot[1] - nose[1], spot[0] - nose[0]) - p[F["heading"]]
                sniffing = 0.12 * math.sin(2 * math.pi * 5.0 * time_s + i)
                yaw_tgt[i] = float(np.clip(_wrap(rel), -0.6, 0.6)) + sniffing
                if self.fly and m == "investigate":
                    if t >= mind.wing_until:  # courtship song: one wing, the one nearer the partner
                        mind.wing_until = t + round(rng.uniform(0.3, 1.0) * self.w.fps)
                        lat = np.dot(
                            pose[PARTNER, :2] - p[:2],
                            [math.sin(p[F["heading"]]), -math.cos(p[F["heading"]])],
                        )
                        mind.wing_side = 1.0 if lat > 0 else -1.0
                    wings[i] = (1.35, _WING_REST) if mind.wing_side > 0 else (_WING_REST, 1.35)
            elif m == "idle":
                if mind.idle_walk:
                    tgt[i], v_des[i] = mind.target, 0.3 * L
                yaw_tgt[i] = 0.3 * math.sin(2 * math.pi * 0.4 * time_s)
            elif m == "flee":
                tgt[i], v_des[i], arrive[i] = mind.target, 2.6 * L, False
                acc[i], wings[i] = 12.0 * L, (0.15, 0.15)
            elif m == "chase":
                q = pose[PARTNER]
                behind = self._point(q, -0.75, 0.0)
                d = np.linalg.norm(behind - p[:2])
                tgt[i], arrive[i] = (
                    behind
                    + self.v[PARTNER]
                    * 0.25
                    * np.array([math.cos(q[F["heading"]]), math.sin(q[F["heading"]])]),
                    False,
                )
                v_des[i] = np.clip(self.v[PARTNER] + 2.0 * (d - 0.2 * L), 0.5 * L, 4.0 * L)
                acc[i] = 12.0 * L
            elif m in ("attack", "defend"):
                if m == "attack":
                    tgt[i] = self._point(pose[PARTNER], *mind.offset)
                else:
                    tgt[i] = mind.target
                v_des[i], arrive[i] = mind.burst, False
                om_noise[i], om_max[i], acc[i], slow_turns[i] = 7.0, 14.0, 45.0 * L, 0.6
                yaw_tgt[i] = float(rng.uniform(-0.5, 0.5))
                bend_add[i] = float(rng.uniform(-0.5, 0.5))
                wings[i] = (0.8, 0.8)
            elif m == "mount":
                q = pose[PARTNER]
                seat = self._point(q, -0.3, 0.0) + 0.05 * L * math.sin(
                    2 * math.pi * 5.0 * time_s
                ) * np.array([math.cos(q[F["heading"]]), math.sin(q[F["heading"]])])
                if np.linalg.norm(seat - p[:2]) < 0.3 * L:
                    lock[i] = (seat, q[F["heading"]])
                else:
                    tgt[i], v_des[i], arrive[i] = seat, 2.0 * L, False
            elif m == "mounted":
                tgt[i] = self._point(p, 1.5, 0.0)
                v_des[i], om_noise[i] = 0.15 * L, 0.2
            elif m == "huddle":  # press towards the spot; the collisions keep them side by side
                tgt[i], v_des[i], om_noise[i] = self.huddle_spot, 0.8 * L, 0.1
                yaw_tgt[i] = 0.1 * math.sin(2 * math.pi * 0.3 * time_s + i)
        self._integrate(pose, tgt, face, v_des, arrive, om_noise, om_max, acc, slow_turns, lock)
        self._collide(pose, mode)
        self._bound(pose, mode)
        self._articulate(pose, yaw_tgt, bend_add, wings)

    def _integrate(
        self, pose, tgt, face, v_des, arrive, om_noise, om_max, acc, slow_turns, lock
    ) -> None:
        dt, L, rng = self.dt, self.L, self.rng
        xy = pose[:, :2]
        th = pose[:, F["heading"]]
        has = ~np.isnan(tgt[:, 0])
        d = np.where(has[:, None], tgt - xy, 0.0)
        dist = np.linalg.norm(d, axis=1)
        th_des = np.where(has & (dist > 1e-6), np.arctan2(d[:, 1], d[:, 0]), th)
        facing = ~np.isnan(face[:, 0]) & (dist < 0.35 * L)
        fd = np.where(facing[:, None], face - xy, 0.0)
        th_des = np.where(facing, np.arctan2(fd[:, 1], fd[:, 0]), th_des)
        delta = _wrap(th_des - th)
        om_des = np.clip(6.0 * delta, -om_max, om_max)
        self.om += np.clip(om_des - self.om, -40.0 * dt, 40.0 * dt)
        self.om += om_noise * math.sqrt(dt) * rng.standard_normal(self.n) * 3.0
        vd = np.where(has, v_des, 0.0) * np.clip(np.cos(delta), slow_turns, 1.0)
        vd = np.where(arrive, np.minimum(vd, 2.5 * dist), vd)
        self.v += np.clip(vd - self.v, -acc * dt, acc * dt)
        self.v = np.maximum(self.v, 0.0)
        th = th + self.om * dt
        pose[:, F["heading"]] = _wrap(th)
        pose[:, 0] += self.v * np.cos(th) * dt
        pose[:, 1] += self.v * np.sin(th) * dt
        for i, (seat, heading) in lock.items():
            step = seat - pose[i, :2]
            cap = 3.0 * L * dt
            n = np.linalg.norm(step)
            step = step * min(0.4, cap / max(n, 1e-9))
            pose[i, :2] += step
            dth = _wrap(heading - pose[i, F["heading"]])
            pose[i, F["heading"]] = _wrap(pose[i, F["heading"]] + 0.4 * dth)
            self.v[i] = np.linalg.norm(step) / dt
            self.om[i] = 0.4 * dth / dt

    def _collide(self, pose: np.ndarray, mode: list[str]) -> None:
        """Push overlapping bodies apart (a little per frame, so separations look like walking)."""
        n, L = self.n, self.L
        if n < 2:
            return
        th = pose[:, F["heading"]]
        fwd = np.stack([np.cos(th), np.sin(th)], 1)
        a = pose[:, :2] - 0.45 * L * fwd
        b = pose[:, :2] + 0.45 * L * fwd
        ii, jj = np.triu_indices(n, 1)
        ca, cb = _segment_closest(a[ii], b[ii], a[jj], b[jj])
        sep = cb - ca
        dist = np.linalg.norm(sep, axis=1)
        # axis positions of the closest points, -0.45..0.45 body lengths
        si = np.sum((ca - pose[ii, :2]) * fwd[ii], axis=1) / L
        sj = np.sum((cb - pose[jj, :2]) * fwd[jj], axis=1) / L
        widths = _half_width(si) + _half_width(sj)
        clear = np.full(len(ii), _CLEAR_DEFAULT)
        for k, (i, j) in enumerate(zip(ii, jj, strict=True)):
            mi, mj = mode[i], mode[j]
            pair = {int(i), int(j)}
            if pair == {ACTOR, PARTNER} and "mount" in (mi, mj):
                clear[k] = 0.0
            elif pair == {ACTOR, PARTNER} and "attack" in (mi, mj):
                clear[k] = _CLEAR_ATTACK
            elif mi in ("sniff", "investigate", "approach", "huddle") or mj in (
                "sniff",
                "investigate",
                "approach",
            ):
                clear[k] = _CLEAR_CONTACT
        deficit = np.maximum(clear * widths * L - dist, 0.0)
        if not deficit.any():
            return
        direction = np.where(
            dist[:, None] > 1e-6,
            sep / np.maximum(dist, 1e-6)[:, None],
            fwd[jj] @ np.array([[0, 1], [-1, 0]]),
        )
        push = np.minimum(deficit, 0.06 * L)[:, None] * direction * 0.5
        np.subtract.at(pose[:, :2], ii, push)
        np.add.at(pose[:, :2], jj, push)

    def _bound(self, pose: np.ndarray, mode: list[str]) -> None:
        """Keep bodies inside the arena walls (or, with leave_fov, near the view)."""
        L = self.L
        for i in range(self.n):
            if mode[i] == "leave" or (self.w.cfg.leave_fov and not self._in_view(pose[i])):
                lo = -2.2 * L * np.ones(2)
                hi = np.array([self.w.width, self.w.height]) + 2.2 * L
                pose[i, :2] = np.clip(pose[i, :2], lo, hi)
                continue
            th = pose[i, F["heading"]]
            fwd = np.array([math.cos(th), math.sin(th)])
            ends = np.stack([pose[i, :2] + 0.5 * L * fwd, pose[i, :2] - 0.5 * L * fwd])
            lo, hi = self.box[:2] + 0.06 * L, self.box[2:] - 0.06 * L
            under = np.maximum(lo - ends, 0).max(axis=0)
            over = np.maximum(ends - hi, 0).max(axis=0)
            pose[i, :2] += under - over

    def _articulate(self, pose: np.ndarray, yaw_tgt, bend_add, wings) -> None:
        dt, L = self.dt, self.L
        a = min(1.0, 8.0 * dt)
        if self.fly:
            pose[:, F["bend"]] = 0.0
            pose[:, F["yaw"]] += (0.3 * yaw_tgt - pose[:, F["yaw"]]) * a
            pose[:, F["wing_l"]] += (wings[:, 0] - pose[:, F["wing_l"]]) * min(1.0, 15.0 * dt)
            pose[:, F["wing_r"]] += (wings[:, 1] - pose[:, F["wing_r"]]) * min(1.0, 15.0 * dt)
            pose[:, F["gait"]] = (pose[:, F["gait"]] + 2 * np.pi * self.v / (0.3 * L) * dt) % (
                2 * np.pi
            )
            pose[:, F["stride"]] = 0.07 * np.minimum(1.0, self.v / L)
            return
        bend = np.clip(self.om / 7.0, -1.0, 1.0) * 0.7 + bend_add
        pose[:, F["bend"]] += (np.clip(bend, -1.2, 1.2) - pose[:, F["bend"]]) * a
        pose[:, F["yaw"]] += (np.clip(yaw_tgt, -0.8, 0.8) - pose[:, F["yaw"]]) * min(1.0, 12.0 * dt)
        freq = 0.8 + 1.2 * self.v / L
        pose[:, F["tail_phase"]] = (pose[:, F["tail_phase"]] + 2 * np.pi * freq * dt) % (2 * np.pi)
        amp = 0.15 + 0.3 * np.minimum(self.v / (2 * L), 1.0)
        pose[:, F["tail_amp"]] += (amp - pose[:, F["tail_amp"]]) * a
