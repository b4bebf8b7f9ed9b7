"""Articulated top-view bodies: pose -> named keypoints, and drawing with part shading.

A pose is a float vector with the fields of :data:`POSE_FIELDS`: the mid-body position
``x, y`` (pixels), ``heading`` (radians, image coordinates with y down), the spine ``bend``
(total bend angle from tail base to neck), the head ``yaw`` relative to the spine, the tail
wave ``tail_phase`` and amplitude ``tail_amp``, the fly wing spreads ``wing_l, wing_r``
(radians from the body axis), the leg ``gait`` phase and ``stride`` (in body lengths).

Keypoint geometry is vectorised over any leading dimensions, so one call turns a whole
video's poses ``(frames, agents, fields)`` into ``(frames, agents, K, 2)`` keypoints; the
drawing code uses the same geometry, so keypoints sit on the parts they name. Pixel centres
are at integer coordinates (OpenCV convention): keypoint ``(x, y)`` lies in pixel
``(floor(x + 0.5), floor(y + 0.5))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

POSE_FIELDS = (
    "x",
    "y",
    "heading",
    "bend",
    "yaw",
    "tail_phase",
    "tail_amp",
    "wing_l",
    "wing_r",
    "gait",
    "stride",
)
F = {name: i for i, name in enumerate(POSE_FIELDS)}

SHIFT = 4  # OpenCV fixed-point bits: sub-pixel drawing keeps slow motion smooth
_SCALE = float(1 << SHIFT)

Color = tuple[int, int, int]


def _dir(angle: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 2) of angles (...)."""
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _left(angle: np.ndarray) -> np.ndarray:
    """The animal's left side seen from above, image y pointing down."""
    return _dir(angle - np.pi / 2)


def _fx(points: np.ndarray) -> np.ndarray:
    """Float pixel coordinates -> OpenCV fixed-point int32."""
    return np.round(np.asarray(points) * _SCALE).astype(np.int32)


def _pt(point: np.ndarray) -> tuple[int, int]:
    p = _fx(point)
    return int(p[0]), int(p[1])


# ------------------------------------------------------------------------------ palettes


@dataclass(frozen=True)
class Coat:
    """Colours (RGB) of one animal's parts."""

    body: Color
    back: Color  # dorsal highlight, lighter than body: reads as a rounded back
    head: Color
    ears: Color
    eyes: Color
    tail: Color
    wings: Color = (0, 0, 0)
    stripes: Color = (0, 0, 0)


MOUSE_COATS = (
    # same-appearance default: agouti brown, darker head, greyish-pink ears and tail. Ears and
    # tail are darker than the floor, as on real bedding: pinker ones of the floor's own
    # luminance would be invisible in the grey-level videos most labs record.
    Coat((92, 78, 66), (118, 102, 88), (62, 52, 46), (124, 94, 92), (12, 10, 10), (122, 98, 92)),
    # CalMS21-like black resident and white intruder
    Coat((38, 36, 36), (62, 58, 58), (22, 21, 21), (110, 84, 84), (4, 4, 4), (88, 74, 74)),
    Coat(
        (226, 222, 216),
        (244, 242, 238),
        (196, 190, 184),
        (236, 166, 166),
        (170, 30, 40),
        (232, 184, 178),
    ),
    Coat(
        (140, 108, 70),
        (166, 132, 92),
        (104, 80, 52),
        (196, 140, 130),
        (12, 10, 10),
        (172, 130, 118),
    ),
    Coat(
        (128, 128, 132),
        (154, 154, 158),
        (92, 92, 96),
        (190, 146, 146),
        (12, 10, 10),
        (160, 136, 136),
    ),
)
FLY_COATS = (
    Coat(
        (120, 88, 56),
        (140, 104, 68),
        (132, 96, 60),
        (0, 0, 0),
        (160, 38, 32),
        (0, 0, 0),
        wings=(182, 184, 190),
        stripes=(58, 42, 28),
    ),
    Coat(
        (84, 62, 40),
        (100, 76, 50),
        (96, 70, 46),
        (0, 0, 0),
        (150, 34, 30),
        (0, 0, 0),
        wings=(176, 178, 186),
        stripes=(40, 30, 20),
    ),
    Coat(
        (170, 132, 86),
        (190, 150, 100),
        (178, 138, 90),
        (0, 0, 0),
        (176, 44, 36),
        (0, 0, 0),
        wings=(190, 192, 198),
        stripes=(92, 68, 44),
    ),
)


def coats(body: str, appearance: str, agents: int) -> list[Coat]:
    """The coat of every agent: all identical for ``same``, distinct ones for ``different``."""
    table = MOUSE_COATS if body == "mouse" else FLY_COATS
    if appearance == "same":
        return [table[0]] * agents
    distinct = table[1:]
    return [distinct[i % len(distinct)] for i in range(agents)]


# ------------------------------------------------------------------------------ bodies


class Body:
    """Interface of a body model; see :class:`MouseBody` and :class:`FlyBody`."""

    name: str
    keypoints: tuple[str, ...]
    skeleton: tuple[tuple[str, str], ...]
    radius: float  # half width of the capsule used for collisions, in body lengths

    def __init__(self, length: float):
        self.length = float(length)

    def keypoints_xy(self, pose: np.ndarray) -> np.ndarray:
        """Keypoints ``(..., K, 2)`` of poses ``(..., len(POSE_FIELDS))``."""
        raise NotImplementedError

    def draw(
        self, rgb: np.ndarray, labels: np.ndarray, pose: np.ndarray, coat: Coat, slot: int
    ) -> None:
        """Draw one agent onto ``rgb`` (anti-aliased) and its silhouette as ``slot`` onto ``labels``."""
        raise NotImplementedError


# --- mouse

# Spine samples from tail base (s=-0.5) to nose (s=0.5) in body lengths; the head (s > NECK)
# turns by the yaw, blended over the neck so the outline never folds over itself.
_S = np.linspace(-0.5, 0.5, 21)
_NECK = 0.2
_I_HIP, _I_NECK, _I_EAR, _I_EYE = 3, 14, 16, 18
_HALF_WIDTH = np.interp(
    _S,
    [-0.5, -0.42, -0.3, -0.15, 0.0, 0.1, 0.2, 0.28, 0.36, 0.43, 0.48, 0.5],
    [0.06, 0.14, 0.18, 0.198, 0.186, 0.156, 0.112, 0.124, 0.11, 0.075, 0.04, 0.016],
)
_EAR_LAT = 0.115
_TAIL_U = np.linspace(0.0, 0.85, 10)
_TAIL_WIDTH = (0.05, 0.036, 0.026)  # near, middle, far thirds of the tail


class MouseBody(Body):
    """Mouse seen from above: CalMS21's 7 keypoints plus the tail tip."""

    name = "mouse"
    keypoints = (
        "nose",
        "left_ear",
        "right_ear",
        "neck",
        "left_hip",
        "right_hip",
        "tail_base",
        "tail_tip",
    )
    skeleton = (
        ("nose", "left_ear"),
        ("nose", "right_ear"),
        ("left_ear", "neck"),
        ("right_ear", "neck"),
        ("neck", "left_hip"),
        ("neck", "right_hip"),
        ("left_hip", "tail_base"),
        ("right_hip", "tail_base"),
        ("tail_base", "tail_tip"),
    )
    radius = 0.15

    def _spine(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Spine points ``(..., 21, 2)`` and their direction angles ``(..., 21)``."""
        head = np.clip((_S - _NECK + 0.08) / 0.16, 0.0, 1.0)
        head = head * head * (3 - 2 * head)
        alpha = (
            pose[..., F["heading"], None]
            + pose[..., F["bend"], None] * np.minimum(_S, _NECK)
            + pose[..., F["yaw"], None] * head
        )
        mid = 0.5 * (alpha[..., 1:] + alpha[..., :-1])
        steps = _dir(mid) * (self.length * (_S[1] - _S[0]))
        pts = np.concatenate([np.zeros_like(steps[..., :1, :]), np.cumsum(steps, axis=-2)], axis=-2)
        centre = pose[..., None, [F["x"], F["y"]]]
        pts = pts - pts[..., 10:11, :] + centre  # s = 0 is the pose position
        return pts, alpha

    def _tail(self, pts: np.ndarray, alpha: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Tail points ``(..., 10, 2)`` from the tail base backwards."""
        u = _TAIL_U
        wave = np.sin(pose[..., F["tail_phase"], None] - 2 * np.pi * u / 0.6) * (u / u[-1])
        ang = (
            alpha[..., :1]
            + np.pi
            - pose[..., F["bend"], None] * 0.7 * u
            + pose[..., F["tail_amp"], None] * wave
        )
        mid = 0.5 * (ang[..., 1:] + ang[..., :-1])
        steps = _dir(mid) * (self.length * (u[1] - u[0]))
        return pts[..., :1, :] + np.concatenate(
            [np.zeros_like(steps[..., :1, :]), np.cumsum(steps, axis=-2)], axis=-2
        )

    def keypoints_xy(self, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=np.float64)
        pts, alpha = self._spine(pose)
        L = self.length
        nose = pts[..., -1, :] - 0.02 * L * _dir(alpha[..., -1])
        ear_l = pts[..., _I_EAR, :] + _EAR_LAT * L * _left(alpha[..., _I_EAR])
        ear_r = pts[..., _I_EAR, :] - _EAR_LAT * L * _left(alpha[..., _I_EAR])
        neck = pts[..., _I_NECK, :]
        hip_l = pts[..., _I_HIP, :] + 0.12 * L * _left(alpha[..., _I_HIP])
        hip_r = pts[..., _I_HIP, :] - 0.12 * L * _left(alpha[..., _I_HIP])
        tail_base = pts[..., 0, :]
        tail_tip = self._tail(pts, alpha, pose)[..., -1, :]
        return np.stack([nose, ear_l, ear_r, neck, hip_l, hip_r, tail_base, tail_tip], axis=-2)

    def draw(
        self, rgb: np.ndarray, labels: np.ndarray, pose: np.ndarray, coat: Coat, slot: int
    ) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        L = self.length
        pts, alpha = self._spine(pose)
        normal = _left(alpha)
        tail = self._tail(pts, alpha, pose)
        aa, lab = cv2.LINE_AA, cv2.LINE_8
        # Tail first: the body covers its root.
        thirds = np.array_split(np.arange(len(tail)), 3)
        for part, width in zip(thirds, _TAIL_WIDTH, strict=True):
            idx = np.arange(max(part[0] - 1, 0), part[-1] + 1)
            poly = [_fx(tail[idx])]
            t = max(2, round(2 * width * L))
            cv2.polylines(rgb, poly, False, coat.tail, t, aa, SHIFT)
            cv2.polylines(labels, poly, False, slot, t, lab, SHIFT)

        def outline(scale: float, lo: int = 0, hi: int = len(_S)) -> np.ndarray:
            w = (_HALF_WIDTH[lo:hi] * scale * L)[:, None]
            left = pts[lo:hi] + w * normal[lo:hi]
            right = pts[lo:hi] - w * normal[lo:hi]
            return _fx(np.concatenate([left, right[::-1]]))

        # Shading: a dark rim, the coat, then a lighter back read as a rounded body.
        body = outline(1.0)
        cv2.fillPoly(rgb, [body], coat.head, aa, SHIFT)
        cv2.fillPoly(labels, [body], slot, lab, SHIFT)
        cv2.fillPoly(rgb, [outline(0.82, 0, 16)], coat.body, aa, SHIFT)
        cv2.fillPoly(rgb, [outline(0.5, 2, 14)], coat.back, aa, SHIFT)
        cv2.fillPoly(rgb, [outline(1.0, _I_NECK - 1)], coat.head, aa, SHIFT)
        # Ears protrude from the back of the head; their centres are the ear keypoints.
        axes = (round(0.06 * L * _SCALE), round(0.045 * L * _SCALE))
        ang = float(np.degrees(alpha[_I_EAR]))
        for side in (1.0, -1.0):
            c = _pt(pts[_I_EAR] + side * _EAR_LAT * L * normal[_I_EAR])
            cv2.ellipse(rgb, c, axes, ang, 0, 360, coat.ears, -1, aa, SHIFT)
            cv2.ellipse(labels, c, axes, ang, 0, 360, slot, -1, lab, SHIFT)
            eye = _pt(pts[_I_EYE] + side * 0.052 * L * normal[_I_EYE])
            r = max(1, round(0.016 * L * _SCALE))
            cv2.circle(rgb, eye, r, coat.eyes, -1, aa, SHIFT)
        cv2.circle(
            rgb,
            _pt(pts[-1] - 0.02 * L * _dir(alpha[-1])),
            round(0.018 * L * _SCALE),
            coat.ears,
            -1,
            aa,
            SHIFT,
        )


# --- fly

# Body-frame positions (s along the axis, lateral to the left) in body lengths.
_FLY_HEAD, _FLY_THORAX, _FLY_ABDOMEN = (0.38, 0.075, 0.11), (0.16, 0.15, 0.125), (-0.18, 0.29, 0.14)
_FLY_HINGE = (0.1, 0.04)
_FLY_WING = (0.6, 0.08)  # tip distance from hinge, half width
_FLY_LEGS = (  # root s, root lateral, tip s, tip lateral, gait group
    (0.22, 0.05, 0.44, 0.25, 0),
    (0.16, 0.06, 0.10, 0.34, 1),
    (0.10, 0.05, -0.22, 0.30, 0),
)


class FlyBody(Body):
    """Fly seen from above, with the 13 nodes of the SLEAP fly skeleton."""

    name = "fly"
    keypoints = (
        "head", "thorax", "abdomen", "wingL", "wingR",
        "forelegL4", "forelegR4", "midlegL4", "midlegR4", "hindlegL4", "hindlegR4",
        "eyeL", "eyeR",
    )  # fmt: skip
    skeleton = (
        ("head", "thorax"),
        ("thorax", "abdomen"),
        ("thorax", "wingL"),
        ("thorax", "wingR"),
        ("thorax", "forelegL4"),
        ("thorax", "forelegR4"),
        ("thorax", "midlegL4"),
        ("thorax", "midlegR4"),
        ("thorax", "hindlegL4"),
        ("thorax", "hindlegR4"),
        ("head", "eyeL"),
        ("head", "eyeR"),
    )
    radius = 0.14

    def _frame(self, pose: np.ndarray):
        c = pose[..., [F["x"], F["y"]]]
        th = pose[..., F["heading"]]
        fwd, left = _dir(th), _left(th)
        L = self.length

        def at(s, lat=0.0):
            return c + L * (np.asarray(s)[..., None] * fwd + np.asarray(lat)[..., None] * left)

        return at, th

    def _legs(self, pose: np.ndarray, at):
        """(root, knee, tip) of the 6 legs in keypoint order (L1, R1, L2, R2, L3, R3)."""
        out = []
        for rs, rl, ts, tl, group in _FLY_LEGS:
            for side in (1.0, -1.0):
                phase = pose[..., F["gait"]] + np.pi * ((group + (side < 0)) % 2)
                swing = pose[..., F["stride"]] * np.sin(phase)
                root = at(rs, side * rl)
                tip = at(ts + swing, side * tl)
                knee = at(0.5 * (rs + ts + swing) + 0.04, side * (0.5 * (rl + tl) + 0.07))
                out.append((root, knee, tip))
        return out

    def _wings(self, pose: np.ndarray, at, th):
        hinges, tips, angles = [], [], []
        for side, field in ((1.0, "wing_l"), (-1.0, "wing_r")):
            ang = th + np.pi + side * pose[..., F[field]]
            hinge = at(_FLY_HINGE[0], side * _FLY_HINGE[1])
            hinges.append(hinge)
            tips.append(hinge + self.length * _FLY_WING[0] * _dir(ang))
            angles.append(ang)
        return hinges, tips, angles

    def keypoints_xy(self, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, dtype=np.float64)
        at, th = self._frame(pose)
        _, tips, _ = self._wings(pose, at, th)
        legs = [tip for _, _, tip in self._legs(pose, at)]
        yaw = pose[..., F["yaw"]]
        head_c = at(_FLY_HEAD[0])
        hdir = _dir(th + yaw)
        hleft = _left(th + yaw)
        L = self.length
        head = head_c + 0.06 * L * hdir
        eye_l = head_c - 0.01 * L * hdir + 0.075 * L * hleft
        eye_r = head_c - 0.01 * L * hdir - 0.075 * L * hleft
        pts = [head, at(_FLY_THORAX[0]), at(-0.45), tips[0], tips[1], *legs, eye_l, eye_r]
        return np.stack(pts, axis=-2)

    def draw(
        self, rgb: np.ndarray, labels: np.ndarray, pose: np.ndarray, coat: Coat, slot: int
    ) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        L = self.length
        at, th = self._frame(pose)
        aa, lab = cv2.LINE_AA, cv2.LINE_8
        deg = float(np.degrees(th))
        t = max(1, round(0.022 * L))
        for root, knee, tip in self._legs(pose, at):
            poly = [_fx(np.stack([root, knee, tip]))]
            cv2.polylines(rgb, poly, False, coat.stripes, t, aa, SHIFT)
            cv2.polylines(labels, poly, False, slot, max(t, 2), lab, SHIFT)

        def ellipse(centre, axes, angle, color, img, line):
            ax = (round(axes[0] * L * _SCALE), round(axes[1] * L * _SCALE))
            cv2.ellipse(img, _pt(centre), ax, angle, 0, 360, color, -1, line, SHIFT)

        s, a, b = _FLY_ABDOMEN
        ellipse(at(s), (a, b), deg, coat.body, rgb, aa)
        ellipse(at(s), (a, b), deg, slot, labels, lab)
        for k in (-0.55, -0.2, 0.15):  # dark tergite bands across the abdomen
            half = b * np.sqrt(1 - k * k) * 0.92
            band = [_fx(np.stack([at(s + k * a, half), at(s + k * a, -half)]))]
            cv2.polylines(rgb, band, False, coat.stripes, max(1, round(0.04 * L)), aa, SHIFT)
        s, a, b = _FLY_THORAX
        ellipse(at(s), (a, b), deg, coat.body, rgb, aa)
        ellipse(at(s), (a, b), deg, slot, labels, lab)
        ellipse(at(s - 0.01), (a * 0.6, b * 0.55), deg, coat.back, rgb, aa)
        hdeg = float(np.degrees(th + pose[F["yaw"]]))
        hdir, hleft = _dir(th + pose[F["yaw"]]), _left(th + pose[F["yaw"]])
        s, a, b = _FLY_HEAD
        ellipse(at(s), (a, b), hdeg, coat.head, rgb, aa)
        ellipse(at(s), (a, b), hdeg, slot, labels, lab)
        for side in (1.0, -1.0):
            eye = at(s) - 0.01 * L * hdir + side * 0.075 * L * hleft
            ellipse(eye, (0.045, 0.04), hdeg, coat.eyes, rgb, aa)
            ellipse(eye, (0.045, 0.04), hdeg, slot, labels, lab)
        # Wings lie over the abdomen; their veins make them read as wings, not body.
        hinges, tips, angles = self._wings(pose, at, th)
        for hinge, tip, ang in zip(hinges, tips, angles, strict=True):
            centre = 0.5 * (hinge + tip) + 0.01 * L * _dir(ang)
            wdeg = float(np.degrees(ang))
            ellipse(centre, (_FLY_WING[0] / 2 + 0.02, _FLY_WING[1]), wdeg, coat.wings, rgb, aa)
            ellipse(centre, (_FLY_WING[0] / 2 + 0.02, _FLY_WING[1]), wdeg, slot, labels, lab)
            vein = [_fx(np.stack([hinge, tip]))]
            cv2.polylines(rgb, vein, False, coat.stripes, 1, aa, SHIFT)


def make_body(name: str, length: float) -> Body:
    """The body model ``mouse`` or ``fly`` with the given body length in pixels."""
    if name == "mouse":
        return MouseBody(length)
    if name == "fly":
        return FlyBody(length)
    raise ValueError(f"unknown body {name!r}; expected mouse or fly")
