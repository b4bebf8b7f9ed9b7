"""The camera side of the world: textured arena floor, lighting, optical blur, sensor noise."""

from __future__ import annotations

import math

import cv2
import numpy as np


def _octaves(
    height: int, width: int, cells: tuple[float, ...], rng: np.random.Generator
) -> np.ndarray:
    """Smooth value noise in about [-1, 1]: random grids of the given cell sizes, upsampled."""
    out = np.zeros((height, width), np.float32)
    for cell in cells:
        gh, gw = max(2, math.ceil(height / cell)), max(2, math.ceil(width / cell))
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        out += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    return out / math.sqrt(len(cells))


def wall_width(width: int, height: int) -> int:
    """Width in pixels of the cage wall band drawn along the frame border."""
    return max(3, round(0.035 * min(width, height)))


def make_background(
    width: int, height: int, body: str, walls: bool, rng: np.random.Generator
) -> np.ndarray:
    """A static top-view arena floor (RGB uint8) with texture and, optionally, cage walls.

    Mice get a bedding texture (multi-scale grain plus scattered chips); flies a smooth
    light arena floor with faint grain and specks, as in Fly vs. Fly recordings.
    """
    unit = min(width, height) / 256.0  # texture scale follows the frame size
    if body == "mouse":
        base = np.array([150, 138, 118], np.float32)
        grain = _octaves(height, width, (3 * unit, 12 * unit, 60 * unit), rng)
        img = base + 16.0 * grain[..., None] * np.array([1.0, 0.95, 0.85], np.float32)
        img = np.clip(img, 0, 255).astype(np.uint8)
        n_chips = int(width * height / (90 * unit * unit))
        xs = rng.uniform(0, width, n_chips)
        ys = rng.uniform(0, height, n_chips)
        lengths = rng.uniform(1.0, 3.5, n_chips) * unit
        angles = rng.uniform(0, 180, n_chips)
        tones = rng.uniform(-38, 38, n_chips)
        for x, y, ln, a, tone in zip(xs, ys, lengths, angles, tones, strict=True):
            color = tuple(int(np.clip(c + tone, 0, 255)) for c in (150, 138, 118))
            axes = (max(1, round(ln * 16)), max(1, round(0.45 * ln * 16)))
            cv2.ellipse(
                img, (round(x * 16), round(y * 16)), axes, a, 0, 360, color, -1, cv2.LINE_AA, 4
            )
        wall = (96, 100, 108)
    else:
        base = np.array([214, 210, 200], np.float32)
        grain = _octaves(height, width, (2 * unit, 20 * unit, 90 * unit), rng)
        img = np.clip(base + 5.0 * grain[..., None], 0, 255).astype(np.uint8)
        n_specks = int(width * height / (900 * unit * unit))
        for _ in range(n_specks):
            x, y = rng.uniform(0, width), rng.uniform(0, height)
            tone = int(rng.uniform(150, 195))
            r = max(1, round(rng.uniform(0.4, 1.2) * unit * 16))
            cv2.circle(
                img, (round(x * 16), round(y * 16)), r, (tone, tone, tone - 6), -1, cv2.LINE_AA, 4
            )
        wall = (172, 172, 168)
    if walls:
        w = wall_width(width, height)
        yy, xx = np.mgrid[0:height, 0:width]
        edge = np.minimum.reduce([xx, yy, width - 1 - xx, height - 1 - yy]).astype(np.float32)
        band = np.clip((w - edge) / w, 0.0, 1.0)
        wall_img = np.array(wall, np.float32) * (0.85 + 0.15 * (edge / w))[..., None]
        # a soft shadow of the wall falls on the floor just inside it
        shadow = 1.0 - 0.25 * np.clip(1.0 - (edge - w) / (1.5 * w), 0.0, 1.0) * (edge >= w)
        img = img.astype(np.float32) * shadow[..., None]
        img = img * (1 - band[..., None]) + wall_img * band[..., None]
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


_BANK_PAD = 32  # noise bank margin: 33 x 33 distinct per-frame shifts


class Camera:
    """Static uneven illumination, slow lighting drift and flicker, blur and sensor noise.

    Sensor noise is Gaussian luminance noise (shared by the channels, as from the mono or
    low-chroma sensors of top-view rigs). For speed it is drawn once per video into a bank a
    little larger than the frame and read at a random shift every frame: frame-to-frame it
    is as unpredictable at any pixel as fresh noise, at a fraction of the cost.

    Parameters
    ----------
    width, height
        Frame size.
    fps
        Frame rate (the lighting drift has periods in seconds).
    noise
        Standard deviation of the sensor noise in grey levels.
    blur
        Whether to apply the slight optical blur.
    rng
        Draws the illumination field, drift phases and noise bank.
    """

    def __init__(
        self,
        width: int,
        height: int,
        fps: float,
        noise: float,
        blur: bool,
        rng: np.random.Generator,
    ):
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        cx, cy = rng.uniform(0.3, 0.7) * width, rng.uniform(0.3, 0.7) * height
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * (width**2 + height**2))
        ang = rng.uniform(0, 2 * np.pi)
        ramp = np.cos(ang) * (xx / width - 0.5) + np.sin(ang) * (yy / height - 0.5)
        field = (1.06 - 0.28 * r2 + 0.12 * ramp).astype(np.float32)
        self.illumination = np.ascontiguousarray(np.repeat(field[..., None], 3, axis=2))
        self.fps = fps
        self.noise = float(noise)
        self.blur = blur
        self.phases = rng.uniform(0, 2 * np.pi, 3)
        self.bank: np.ndarray | None = None
        if self.noise > 0:
            luma = rng.standard_normal((height + _BANK_PAD, width + _BANK_PAD), dtype=np.float32)
            self.bank = np.repeat((luma * self.noise)[..., None], 3, axis=2)

    def gain(self, frame: int, rng: np.random.Generator) -> float:
        """Global brightness of ``frame``: slow drift (7 s, 2.3 s periods) and flicker."""
        t = frame / self.fps
        slow = 0.05 * math.sin(2 * math.pi * t / 7.0 + self.phases[0])
        mid = 0.02 * math.sin(2 * math.pi * t / 2.3 + self.phases[1])
        return 1.0 + slow + mid + 0.008 * float(rng.standard_normal())

    def expose(self, scene: np.ndarray, frame: int, rng: np.random.Generator) -> np.ndarray:
        """Turn the drawn scene (RGB uint8) into the recorded frame (RGB uint8)."""
        if self.blur:
            scene = cv2.GaussianBlur(scene, (0, 0), 0.7)
        img = cv2.multiply(scene, self.illumination, dtype=cv2.CV_32F, scale=self.gain(frame, rng))
        if self.bank is None:
            return np.clip(img, 0, 255).astype(np.uint8)
        h, w = scene.shape[:2]
        dy, dx = rng.integers(0, _BANK_PAD + 1, 2)
        return cv2.add(img, self.bank[dy : dy + h, dx : dx + w], dtype=cv2.CV_8U)
