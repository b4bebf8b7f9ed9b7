"""Exact image geometry of the discovery stage: letterbox resizing and agent-centred crops.

Every resize, pad, crop and rotation is an affine map between pixel coordinates, kept as a
:class:`Affine`, so keypoints (and their covariances) predicted in the network's input can be
mapped back to the original frame exactly.

Convention: a pixel's *centre* has integer coordinates, ``x`` is the column and ``y`` the row
(y points down), as in OpenCV's ``warpAffine``. Resizing a ``w``-pixel axis to ``nw`` pixels maps
``x -> (x + 0.5) * nw / w - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Affine:
    """An affine map ``p -> A p + b`` between pixel coordinates.

    Attributes
    ----------
    matrix
        (2, 3) float64 array ``[A | b]``.
    """

    matrix: np.ndarray

    @staticmethod
    def identity() -> Affine:
        return Affine(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))

    @property
    def linear(self) -> np.ndarray:
        """The (2, 2) linear part ``A``."""
        return self.matrix[:, :2]

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points of shape (..., 2) (x, y)."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.linear.T + self.matrix[:, 2]

    def apply_cov(self, cov: np.ndarray) -> np.ndarray:
        """Map covariance matrices of shape (..., 2, 2): ``A C A^T``."""
        a = self.linear
        return a @ np.asarray(cov, dtype=np.float64) @ a.T

    def inverse(self) -> Affine:
        """The inverse map."""
        a_inv = np.linalg.inv(self.linear)
        return Affine(np.concatenate([a_inv, -(a_inv @ self.matrix[:, 2])[:, None]], axis=1))

    def then(self, other: Affine) -> Affine:
        """The map ``other(self(p))``: first this one, then ``other``."""
        a = other.linear @ self.linear
        b = other.linear @ self.matrix[:, 2] + other.matrix[:, 2]
        return Affine(np.concatenate([a, b[:, None]], axis=1))

    def scale(self) -> float:
        """Geometric-mean scale factor (sqrt of |det A|)."""
        return float(np.sqrt(abs(np.linalg.det(self.linear))))


def resize_affine(w: int, h: int, nw: int, nh: int) -> Affine:
    """The map from pixels of a (h, w) image to those of its (nh, nw) resize."""
    sx, sy = nw / w, nh / h
    return Affine(np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]]))


def letterbox_affine(w: int, h: int, size: int, keep_aspect: bool = True) -> Affine:
    """The map from a (h, w) frame to a ``size`` x ``size`` input.

    With ``keep_aspect`` the frame is scaled to fit and centred, the rest padded; otherwise it
    is stretched to the square.
    """
    if not keep_aspect:
        return resize_affine(w, h, size, size)
    nw, nh = _fit(w, h, size)
    pad_x, pad_y = (size - nw) // 2, (size - nh) // 2
    m = resize_affine(w, h, nw, nh).matrix.copy()
    m[0, 2] += pad_x
    m[1, 2] += pad_y
    return Affine(m)


def _fit(w: int, h: int, size: int) -> tuple[int, int]:
    s = size / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def crop_affine(cx: float, cy: float, theta: float, crop_size: float, out_size: int) -> Affine:
    """The map from frame pixels to an ``out_size`` square crop.

    The crop covers ``crop_size`` frame pixels centred on ``(cx, cy)`` and is rotated by
    ``-theta``, so that the direction at angle ``theta`` (radians, from +x towards +y) becomes +x.
    """
    s = out_size / crop_size
    c, si = np.cos(theta), np.sin(theta)
    rot = np.array([[c, si], [-si, c]])  # rotation by -theta
    a = s * rot
    centre = (out_size - 1) / 2.0
    b = np.array([centre, centre]) - a @ np.array([cx, cy])
    return Affine(np.concatenate([a, b[:, None]], axis=1))


def warp_image(
    img: np.ndarray, affine: Affine, size: int, reduced: dict | None = None
) -> np.ndarray:
    """Resample an image (H, W[, C]) uint8 into a ``size`` square through ``affine``.

    When the map shrinks the image by more than 1.5x, the frame is first reduced with area
    averaging (and the map adjusted exactly), so small inputs do not alias.

    ``reduced``: a dict the caller keeps for this one image, to which its area-reduced copies
    are added by size. The reduction of a whole large frame costs more than the crop itself
    (17 ms for a 1024 px frame, against well under 1 ms for the warp), so several crops of one
    frame at one scale (its agents, or the windows of several frames) share it; the result is
    the same as without the dict.
    """
    h, w = img.shape[:2]
    key = _reduced_size(w, h, affine.scale())
    if key is not None:
        img = _area_reduced(img, key, {} if reduced is None else reduced)
        affine = resize_affine(w, h, *key).inverse().then(affine)
    return cv2.warpAffine(
        img, affine.matrix, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )


def reduce_frame(img: np.ndarray, crop_size: float, out_size: int) -> dict:
    """The per-frame dict of :func:`warp_image` for crops of ``crop_size`` frame pixels to
    ``out_size``, filled in advance: the frame's area-reduced copy, or empty when such crops
    warp the frame directly.

    The heatmaps stage makes it in its decoding thread, so the reduction runs beside the
    model. A crop whose map rounds to another size (its rotation changes the scale in the
    last digits) reduces the frame itself, so the result is always that of :func:`warp_image`
    alone.
    """
    h, w = img.shape[:2]
    reduced: dict = {}
    key = _reduced_size(w, h, out_size / crop_size)
    if key is not None:
        _area_reduced(img, key, reduced)
    return reduced


def _reduced_size(w: int, h: int, scale: float) -> tuple[int, int] | None:
    """The size a (h, w) image is area-reduced to before a warp of this scale (``None``: the
    warp shrinks it by at most 1.5x and reads it directly)."""
    if scale >= 1 / 1.5:
        return None
    return max(1, round(w * scale)), max(1, round(h * scale))


def _area_reduced(img: np.ndarray, size: tuple[int, int], reduced: dict) -> np.ndarray:
    """``img`` area-averaged to ``size`` (w, h), made once per ``reduced`` dict."""
    if size not in reduced:
        reduced[size] = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return reduced[size]


def warp_labels(labels: np.ndarray, affine: Affine, size: int) -> np.ndarray:
    """Resample a label map (H, W) with nearest-neighbour through ``affine`` (0 outside)."""
    return cv2.warpAffine(
        labels, affine.matrix, (size, size), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
    )


def letterbox_image(
    img: np.ndarray, size: int, keep_aspect: bool = True
) -> tuple[np.ndarray, Affine]:
    """Letterbox an image (area-averaged when shrinking); returns it and its affine map."""
    h, w = img.shape[:2]
    affine = letterbox_affine(w, h, size, keep_aspect)
    nw, nh = (size, size) if not keep_aspect else _fit(w, h, size)
    interp = cv2.INTER_AREA if nw < w else cv2.INTER_LINEAR
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    out = np.zeros((size, size) + img.shape[2:], dtype=img.dtype)
    pad_x, pad_y = (size - nw) // 2, (size - nh) // 2
    out[pad_y : pad_y + nh, pad_x : pad_x + nw] = small
    return out, affine


@dataclass(frozen=True)
class Pose:
    """Centroid, long-axis angle, extent and heading of one agent's mask (frame pixels).

    Attributes
    ----------
    cx, cy
        Centroid.
    theta
        Direction of the mask's major axis in radians (from +x towards +y), in (-pi/2, pi/2].
    radius
        Distance from the centroid to the farthest mask pixel, plus half a pixel.
    heading
        Direction the agent faces (radians, same convention; ``theta`` or ``theta + pi``), from
        the segment tracks (:mod:`stages.segment.heading`); NaN when not known.
    """

    cx: float
    cy: float
    theta: float
    radius: float
    heading: float = float("nan")


def crop_angle(pose: Pose, align: str) -> float:
    """The frame direction (radians) that a crop with this ``align`` turns to +x.

    ``heading`` needs a finite ``pose.heading`` (``ValueError`` otherwise).
    """
    if align == "none":
        return 0.0
    if align == "major_axis":
        return pose.theta
    if align == "heading":
        if not np.isfinite(pose.heading):
            raise ValueError("align: heading needs the agent's heading (from the segment tracks)")
        return pose.heading
    raise ValueError(f"align: unknown value {align!r} (none, major_axis or heading)")


def mask_pose(mask: np.ndarray) -> Pose | None:
    """The :class:`Pose` of a boolean/0-1 mask, or ``None`` when it is empty."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    if pts is None:
        return None
    xy = pts.reshape(-1, 2).astype(np.float64)
    cx, cy = xy.mean(axis=0)
    d = xy - (cx, cy)
    mu20, mu02, mu11 = (d[:, 0] ** 2).mean(), (d[:, 1] ** 2).mean(), (d[:, 0] * d[:, 1]).mean()
    theta = 0.5 * np.arctan2(2 * mu11, mu20 - mu02)
    radius = float(np.sqrt((d**2).sum(axis=1).max())) + 0.5
    return Pose(float(cx), float(cy), float(theta), radius)


_KERNEL3 = np.ones((3, 3), np.uint8)


def agent_crop(
    frame: np.ndarray,
    labels: np.ndarray,
    agent: int,
    pose: Pose,
    crop_size: float,
    out_size: int,
    align: str,
    isolate: bool = False,
    reduced: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, Affine]:
    """Crop one agent: image, its own 0/1 mask (other agents excluded) and the frame->crop map.

    The window is centred on ``pose``'s centroid and turned by :func:`crop_angle` (``heading``:
    the agent faces +x); ``labels`` may be of another frame than ``pose`` (the training pairs
    of ``crop_window: same`` cut frame t+T with the window of frame t). ``isolate``: the other
    agents' pixels take the median colour of the crop's background (pixels outside every
    mask; black when there are none). ``reduced``: the per-frame dict of :func:`warp_image`,
    for several crops of one ``frame``.
    """
    affine = crop_affine(pose.cx, pose.cy, crop_angle(pose, align), crop_size, out_size)
    img = warp_image(frame, affine, out_size, reduced)
    if labels.dtype not in (np.uint8, np.uint16):
        labels = labels.astype(np.uint16)  # agent slots: small non-negative numbers
    # Nearest-neighbour warping picks one frame pixel per crop pixel, so it commutes with a
    # per-pixel test: testing the warped crop gives the same masks as warping the tested
    # frame, at the cost of the crop, not of the whole frame.
    crop_labels = warp_labels(labels, affine, out_size)
    own = (crop_labels == agent).astype(np.uint8)
    if isolate:
        others = ((crop_labels > 0) & (crop_labels != agent)).astype(np.uint8)
        # One pixel more: the blurred rim just outside a mask still shows the animal.
        hide = cv2.dilate(others, _KERNEL3).astype(bool) & ~own.astype(bool)
        if hide.any():
            free = ~(hide | own.astype(bool))
            fill = np.median(img[free], axis=0) if free.any() else np.zeros(img.shape[-1])
            img[hide] = fill.astype(img.dtype)
    return img, own, affine
