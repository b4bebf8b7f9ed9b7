"""Background model and foreground blobs for ``method: background``.

The model is fitted once per video from frames sampled across it (:func:`fit_background`):
the per-pixel median is the background (animals move, so each pixel shows the arena in most
samples) except where an animal rested in most samples: there the floor it hid is taken
from the samples at the bright (or dark) end, the ones taken before it came or after it
left; the polarity is the sign of difference with the stronger tail (``both`` signs only
when asked for), the threshold is
Otsu's on the sampled differences (never below a noise floor), and the typical area of one
animal is the median blob area in samples that show the expected number of separate blobs.

Per frame, :meth:`BackgroundModel.detect` finds candidate regions from the seed pixels of a
strided copy of the frame (whole-frame work on a megapixel image costs more than everything
else), and computes the contrast, thresholds, morphology and exact components inside those
regions only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import BkindError
from pipeline.video import sample_frames

log = logging.getLogger(__name__)


_KERNEL3_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
_KERNEL3_RECT = np.ones((3, 3), np.uint8)


class SegmentError(BkindError):
    """The video cannot be segmented as configured (e.g. no foreground at all)."""


@dataclass
class Blob:
    """One connected foreground component: a boolean mask crop placed at ``(x0, y0)``."""

    x0: int
    y0: int
    mask: np.ndarray
    area: int = field(init=False)
    cx: float = field(init=False)
    cy: float = field(init=False)

    def __post_init__(self) -> None:
        self.area, cx, cy = area_centroid(self.mask)
        self.cx, self.cy = cx + self.x0, cy + self.y0

    @property
    def x1(self) -> int:
        return self.x0 + self.mask.shape[1]

    @property
    def y1(self) -> int:
        return self.y0 + self.mask.shape[0]


def as_u8(mask: np.ndarray) -> np.ndarray:
    """A boolean (or 0/1 uint8) mask as uint8 for OpenCV, without a copy where possible."""
    return mask.view(np.uint8) if mask.dtype == bool else mask.astype(np.uint8, copy=False)


def area_centroid(mask: np.ndarray) -> tuple[int, float, float]:
    """Pixel count and mean column / row of a boolean mask (NaN centroid when empty).

    From image moments, which cost a fraction of listing the pixels; the sums are exact
    integers either way, so the centroid is the same.
    """
    m = cv2.moments(as_u8(mask), binaryImage=True)
    area = int(m["m00"])
    if area == 0:
        return 0, float("nan"), float("nan")
    return area, m["m10"] / area, m["m01"] / area


def _disk(radius: int) -> np.ndarray | None:
    if radius <= 0:
        return None
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _merge_boxes(boxes: list[list[int]]) -> list[list[int]]:
    """Union overlapping ``[x0, y0, x1, y1]`` boxes until none overlap."""
    boxes = [list(b) for b in boxes]
    merged = True
    while merged:
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[0], o[1] = min(o[0], b[0]), min(o[1], b[1])
                    o[2], o[3] = max(o[2], b[2]), max(o[3], b[3])
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return boxes


@dataclass
class BackgroundModel:
    """A fitted background model (see the module docstring).

    Foreground is found by hysteresis: pixels whose contrast exceeds ``threshold`` seed
    blobs (after an opening removes specks), and each blob grows over its connected pixels
    above ``low_threshold``, so faint appendages (tails, legs, wings) joined to a body are
    kept while isolated faint noise is not. Holes inside blobs are filled.
    """

    height: int
    width: int
    polarity: str
    threshold: float
    animal_area: float
    background: np.ndarray | None = None
    low_threshold: float | None = None
    roi: np.ndarray | None = None
    open_radius: int = 1
    close_radius: int = 1
    min_area_fraction: float = 0.2
    fill_holes: bool = True
    gain_compensation: bool = True
    edge_fraction: float = 0.5
    mog2: object | None = None

    def __post_init__(self) -> None:
        self._open = _disk(self.open_radius)
        self._close = _disk(self.close_radius)
        self._edge_kernel = _disk(2)
        # For each nearby maximum l, the smallest contrast d with d >= edge_fraction * l
        # (float32 products, as a direct comparison would use), capped at 255: a pixel
        # is weak when its contrast is below it.
        levels = np.arange(256, dtype=np.float32)
        limit = np.float32(self.edge_fraction) * levels
        self._weak_below = np.minimum(np.searchsorted(levels, limit, side="left"), 255).astype(
            np.uint8
        )
        # Candidate regions are found on a copy about 128 px across.
        self._scale = max(1, min(self.height, self.width) // 128)
        # Gain is measured on a regular grid of about 2000 pixels: a strided view is much
        # cheaper to read than a scattered sample, and animals cover as few of its points.
        self._gain_step = (max(1, self.height // 45), max(1, self.width // 45))
        self._bg_grid = None
        if self.background is not None:
            sy, sx = self._gain_step
            self._bg_grid = self.background[::sy, ::sx].astype(np.float32) + 1.0
        # Candidates come from every ``scale``-th pixel of every ``scale``-th row.
        self._coarse_step = c = self._scale
        self._bg_coarse = None
        if self.background is not None:
            self._bg_coarse = np.ascontiguousarray(self.background[::c, ::c])
        self._roi_coarse = None
        if self.roi is not None:
            self._roi_coarse = (self.roi[::c, ::c] > 0).astype(np.uint8)

    @property
    def min_area(self) -> float:
        """Blobs smaller than this are noise."""
        return max(self.min_area_fraction * self.animal_area, 3.0)

    @property
    def margin(self) -> int:
        """How far (px) a blob may grow beyond its seed region: about half an animal length."""
        return (
            self.open_radius
            + self.close_radius
            + 2 * self._scale
            + int(0.5 * np.sqrt(max(self.animal_area, 1.0)))
        )

    def gain(self, gray: np.ndarray) -> float:
        """Global brightness of ``gray`` relative to the background (flicker, lighting drift).

        The median ratio over a fixed grid of pixels: animals cover too few of them to
        move it.
        """
        if self._bg_grid is None or not self.gain_compensation:
            return 1.0
        sy, sx = self._gain_step
        vals = gray[::sy, ::sx].astype(np.float32) + 1.0
        return float(np.median(vals / self._bg_grid))

    def difference(self, gray: np.ndarray) -> np.ndarray:
        """Animal-minus-background contrast (uint8, 0 where the pixel is like the background)."""
        if self.background is None:
            raise SegmentError("difference(): the mog2 model has no fixed background image")
        return self._contrast(gray, self.background, self.gain(gray))

    def _check(self, gray: np.ndarray) -> None:
        if gray.shape != (self.height, self.width):
            raise SegmentError(
                f"frame is {gray.shape[1]}x{gray.shape[0]}, the background model is "
                f"{self.width}x{self.height}"
            )

    def _contrast(self, gray: np.ndarray, bg: np.ndarray, gain: float) -> np.ndarray:
        """:meth:`difference` of ``gray`` against ``bg`` (the background or a crop of it)."""
        if abs(gain - 1.0) > 0.004:
            bg = cv2.convertScaleAbs(bg, alpha=gain)
        if self.polarity == "light-on-dark":
            return cv2.subtract(gray, bg)
        if self.polarity == "both":
            return cv2.absdiff(gray, bg)
        return cv2.subtract(bg, gray)

    def _mog2_seeds(self, gray: np.ndarray) -> np.ndarray:
        high = cv2.threshold(self.mog2.apply(gray), 127, 255, cv2.THRESH_BINARY)[1]
        return high if self.roi is None else cv2.bitwise_and(high, self.roi)

    def detect(self, gray: np.ndarray) -> tuple[list[Blob], FrameForeground]:
        """Foreground blobs of one grayscale frame, and its seed pixels (see the class docstring).

        Candidate regions are found on a strided copy of the frame; the contrast, thresholds
        and morphology are computed inside those regions only.
        """
        self._check(gray)
        if self.mog2 is not None:
            fg = FrameForeground(self, gray, 1.0, self._mog2_seeds(gray))
            boxes = self._candidates(fg.high)
        else:
            fg = FrameForeground(self, gray, self.gain(gray), None)
            boxes = self._coarse_candidates(gray, fg.gain)
        out = []
        min_area = self.min_area
        for x0, y0, x1, y1 in boxes:
            high, low, diff = fg.crop(x0, y0, x1, y1)
            # Components without OpenCV's statistics, which cost several times the labelling.
            n, lab = cv2.connectedComponents(self._grow(high, low, diff), connectivity=8)
            if n < 2:
                continue
            areas = np.bincount(lab.ravel(), minlength=n)
            for k in np.flatnonzero(areas[1:] >= min_area) + 1:
                bx, by, bw, bh = cv2.boundingRect((lab == k).view(np.uint8))
                out.append(Blob(x0 + bx, y0 + by, lab[by : by + bh, bx : bx + bw] == k))
        return out, fg

    def blobs(self, gray: np.ndarray) -> list[Blob]:
        """Foreground blobs of one grayscale frame."""
        return self.detect(gray)[0]

    def _coarse_candidates(self, gray: np.ndarray, gain: float) -> list[list[int]]:
        """Candidate regions from the seed pixels of a strided copy of the frame.

        Every ``scale``-th pixel of every ``scale``-th row stands for its cell; a 3x3 dilation
        joins the sampled seeds of one animal, and a component must hold about a quarter of
        the smallest animal's seed area (sampled seeds times the cell area) to count.
        """
        c = self._coarse_step
        diff = self._contrast(gray[::c, ::c], self._bg_coarse, gain)
        seeds = cv2.threshold(diff, self.threshold, 1, cv2.THRESH_BINARY)[1]
        if self._roi_coarse is not None:
            seeds = cv2.bitwise_and(seeds, self._roi_coarse)
        where = np.flatnonzero(seeds)
        if len(where) == 0:
            return []
        n, lab = cv2.connectedComponents(cv2.dilate(seeds, _KERNEL3_RECT), connectivity=8)
        seed_px = np.bincount(lab.ravel()[where], minlength=n) * (c * c)
        m = self.margin
        boxes = []
        for k in np.flatnonzero(seed_px[1:] >= 0.25 * self.min_area) + 1:
            x, y, w, h = cv2.boundingRect((lab == k).view(np.uint8))
            # The dilated box is a cell larger than the sampled seeds' on each side (inside
            # the frame), and the seeds of a sampled cell reach up to a cell beyond it.
            boxes.append(
                [
                    max(0, x * c - m),
                    max(0, y * c - m),
                    min(self.width, (x + w) * c + m),
                    min(self.height, (y + h) * c + m),
                ]
            )
        return _merge_boxes(boxes)

    def _candidates(self, high: np.ndarray) -> list[list[int]]:
        s = self._scale
        if s == 1:
            return [[0, 0, self.width, self.height]] if cv2.countNonZero(high) else []
        small = cv2.resize(high, (self.width // s, self.height // s), interpolation=cv2.INTER_AREA)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(
            (small > 0).astype(np.uint8), connectivity=8
        )
        # Seed pixels per component (INTER_AREA averages s x s cells): skip specks early.
        seed_px = np.bincount(lab.ravel(), weights=small.ravel(), minlength=n) * (s * s / 255.0)
        m = self.margin
        boxes = []
        for k in range(1, n):
            if seed_px[k] < 0.25 * self.min_area:
                continue
            x, y, w, h, _ = stats[k]
            boxes.append(
                [
                    max(0, x * s - m),
                    max(0, y * s - m),
                    min(self.width, (x + w) * s + m + s),
                    min(self.height, (y + h) * s + m + s),
                ]
            )
        return _merge_boxes(boxes)

    def _grow(self, high: np.ndarray, low: np.ndarray, diff: np.ndarray | None) -> np.ndarray:
        """Seeds (opened ``high``) grown over connected ``low`` pixels, closed, holes filled.

        With ``edge_fraction`` > 0, a grown pixel must also reach that fraction of the
        largest contrast within 2 px: the edge of a blurred body sits where its contrast has
        fallen to half, whether the body is dark and bold or faint (wings, tails).
        """
        seeds = high
        if self._open is not None:
            seeds = cv2.morphologyEx(high, cv2.MORPH_OPEN, self._open)
        if low is high:
            fg = seeds
        else:
            # Keep the components of the low mask that contain a seed pixel.
            n, lab = cv2.connectedComponents(cv2.bitwise_or(low, seeds), connectivity=8)
            keep = np.zeros(n, np.uint8)
            keep[lab[seeds > 0]] = 255
            keep[0] = 0
            fg = keep[lab]
        if diff is not None and self.edge_fraction > 0:
            # Peel the outer ring where the contrast has not reached half its nearby maximum:
            # the blur halo of a bold edge (a global low threshold cannot tell it from a
            # faint part). Only boundary pixels are tested, so faint parts stay attached.
            ring = cv2.subtract(fg, cv2.erode(fg, _KERNEL3_CROSS))
            # diff < edge_fraction * local, through the smallest contrast that is not weak.
            floor = cv2.LUT(cv2.dilate(diff, self._edge_kernel), self._weak_below)
            weak = cv2.compare(diff, floor, cv2.CMP_LT)
            fg = cv2.subtract(fg, cv2.bitwise_and(ring, weak))
        if self._close is not None:
            fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, self._close)
        if self.fill_holes:
            fg = _fill_holes(fg)
        return fg


class FrameForeground:
    """The contrast and thresholds of one frame, computed on demand inside boxes.

    ``high``: the full-frame seed mask where the model makes one anyway (``mog2``).
    """

    def __init__(self, model: BackgroundModel, gray: np.ndarray, gain: float, high):
        self.model = model
        self.gray = gray
        self.gain = gain
        self.high = high
        # As before the crops: with an ROI, the grow mask is a separate (equal) image.
        self.low = high if high is None or model.roi is None else high.copy()

    def crop(self, x0: int, y0: int, x1: int, y1: int):
        """Seed (high) and grow (low) masks (0/255 uint8) and the contrast inside a box."""
        m = self.model
        if self.high is not None:
            return self.high[y0:y1, x0:x1], self.low[y0:y1, x0:x1], None
        diff = m._contrast(self.gray[y0:y1, x0:x1], m.background[y0:y1, x0:x1], self.gain)
        high = cv2.threshold(diff, m.threshold, 255, cv2.THRESH_BINARY)[1]
        low_t = m.threshold if m.low_threshold is None else m.low_threshold
        low = high
        if low_t < m.threshold:
            low = cv2.threshold(diff, low_t, 255, cv2.THRESH_BINARY)[1]
        if m.roi is not None:
            roi = m.roi[y0:y1, x0:x1]
            high = cv2.bitwise_and(high, roi)
            low = cv2.bitwise_and(low, roi)
        return high, low, diff

    def seeds(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Boolean seed pixels (contrast above the threshold, inside the ROI) of a box."""
        if self.high is not None:
            return self.high[y0:y1, x0:x1] > 0
        m = self.model
        diff = m._contrast(self.gray[y0:y1, x0:x1], m.background[y0:y1, x0:x1], self.gain)
        out = diff > m.threshold
        if m.roi is not None:
            out &= m.roi[y0:y1, x0:x1] > 0
        return out


def _fill_holes(fg: np.ndarray) -> np.ndarray:
    """Fill background regions of a binary (0/255) image that do not touch its border."""
    padded = cv2.copyMakeBorder(fg, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    cv2.floodFill(padded, None, (0, 0), 255)
    # Left at 0 by the fill: the holes; the result is the foreground or a hole.
    return cv2.bitwise_or(fg, cv2.bitwise_not(padded[1:-1, 1:-1]))


def _roi_image(height: int, width: int, roi: list[int] | None, roi_mask: Path | None):
    if roi is None and roi_mask is None:
        return None
    img = np.full((height, width), 255, np.uint8)
    if roi is not None:
        x0, y0, x1, y1 = roi
        if x0 >= width or y0 >= height:
            raise SegmentError(f"roi {roi} lies outside the {width}x{height} frame")
        inside = np.zeros_like(img)
        inside[y0:y1, x0:x1] = 255
        img = inside
    if roi_mask is not None:
        m = cv2.imread(str(roi_mask), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise SegmentError(f"{roi_mask}: cannot read the roi_mask image")
        if m.shape != (height, width):
            raise SegmentError(
                f"{roi_mask}: roi_mask is {m.shape[1]}x{m.shape[0]}, frames are {width}x{height}"
            )
        img = cv2.bitwise_and(img, np.where(m > 0, 255, 0).astype(np.uint8))
    return img


def _auto_polarity(samples: np.ndarray, background: np.ndarray) -> str:
    """The sign of the animals' contrast: the one that more pixels show in some sample.

    An animal passing over a pixel makes one sample of it far darker (or lighter) than the
    median; counting pixels, not difference values, keeps an animal that rested in most
    samples from deciding it: there the median is the animal, and the floor revealed once it
    leaves differs with the other sign, but only over the resting spot, while the animals'
    walks cover far more pixels. Pixels count when the sample furthest from the median is
    beyond 6 noise standard deviations.
    """
    sub = samples[:, ::2, ::2]
    med = background[::2, ::2].astype(np.int16)
    darker = med - sub.min(axis=0)
    lighter = sub.max(axis=0) - med
    noise = _robust_sd(sub[: min(len(sub), 8)].astype(np.int16) - med)
    level = max(6.0 * noise, 8.0)
    # ``both`` is never guessed: parts of the other sign (dark ears, light wings) are common on
    # one animal, and no rule tried told them from animals of the other kind (notes on issue 4).
    dark = int(np.count_nonzero(darker > level))
    light = int(np.count_nonzero(lighter > level))
    return "light-on-dark" if light > dark else "dark-on-light"


def fit_background(
    path: str | Path,
    n_agents: int,
    *,
    method: str = "median",
    n_samples: int = 24,
    polarity: str = "auto",
    threshold: float | None = None,
    low_threshold: float | None = None,
    open_radius: int = 1,
    close_radius: int = 2,
    roi: list[int] | None = None,
    roi_mask: Path | None = None,
    animal_area: float | None = None,
    min_area_fraction: float = 0.2,
    fill_holes: bool = True,
    gain_compensation: bool = True,
    edge_fraction: float = 0.5,
) -> BackgroundModel:
    """Fit a :class:`BackgroundModel` from frames sampled across the video at ``path``.

    Steps: per-pixel median of the samples; polarity from the stronger difference tail;
    where an animal rested in most samples, the floor seen in the others (:func:`_floor`,
    one polarity only); a first threshold; the median again, leaving out each sample's foreground (so an animal
    that rests for a while leaves no ghost in the background); noise level and Otsu
    threshold from the cleaned differences; the typical single-animal area.

    Parameters
    ----------
    path
        Video file or frame folder.
    n_agents
        Expected (maximum) number of animals; used to learn the single-animal area.
    method
        ``median`` or ``mog2``.
    n_samples
        Number of frames to sample.
    polarity, threshold, low_threshold, open_radius, close_radius, roi, roi_mask, animal_area
        As in :class:`stages.segment.SegmentConfig`.
    min_area_fraction, fill_holes, gain_compensation, edge_fraction
        As in :class:`stages.segment.SegmentConfig`.

    Raises
    ------
    SegmentError
        When no foreground is found in any sampled frame, or the ROI does not fit the frames.
    """
    samples = sample_frames(path, n_samples, gray=True)
    k, height, width = samples.shape
    bg = _median(samples)
    if polarity == "auto":
        polarity = _auto_polarity(samples, bg)
    if polarity != "both":
        bg = _floor(path, samples, bg, polarity, n_agents)
    roi_img = _roi_image(height, width, roi, roi_mask)

    def model_for(background: np.ndarray, t: float, low: float | None) -> BackgroundModel:
        return BackgroundModel(
            height=height,
            width=width,
            polarity=polarity,
            threshold=float(t),
            low_threshold=low,
            animal_area=1.0,
            background=background,
            roi=roi_img,
            open_radius=open_radius,
            close_radius=close_radius,
            min_area_fraction=min_area_fraction,
            fill_holes=fill_holes,
            gain_compensation=gain_compensation,
            edge_fraction=edge_fraction,
        )

    t0 = threshold if threshold is not None else _otsu(samples, model_for(bg, 255, None))
    bg = _deghost(samples, bg, model_for(bg, t0, None), t0)
    model = model_for(bg, t0, None)
    diffs = np.stack([model.difference(s) for s in samples])
    noise = _noise(samples, model)
    if threshold is None:
        threshold = max(_otsu_values(diffs), 4.0 * noise, 2.0)
    if low_threshold is None:
        low_threshold = max(2.5 * noise, 0.3 * threshold, 1.0)
    model = model_for(bg, threshold, min(low_threshold, threshold))
    if animal_area is None:
        animal_area = _learn_area(model, samples, n_agents, path)
    model.animal_area = float(animal_area)
    if method == "mog2":
        mog = cv2.createBackgroundSubtractorMOG2(history=500, varThreshold=16, detectShadows=False)
        for s in samples:
            mog.apply(s, learningRate=1.0 / k)
        model.mog2 = mog
    log.info(
        "%s: background %s, %s, threshold %.1f (grow %.1f, noise %.1f), animal area %.0f px",
        path,
        method,
        polarity,
        model.threshold,
        model.low_threshold,
        noise,
        model.animal_area,
    )
    return model


def _otsu_values(diffs: np.ndarray) -> float:
    flat = np.ascontiguousarray(diffs[:, ::2, ::2]).reshape(-1, 1)
    return float(cv2.threshold(flat, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0])


def _otsu(samples: np.ndarray, model: BackgroundModel) -> float:
    diffs = np.stack([model.difference(s) for s in samples])
    return max(_otsu_values(diffs), 2.0)


def _noise(samples: np.ndarray, model: BackgroundModel) -> float:
    """Robust standard deviation of frame minus background (MAD), over a pixel subsample."""
    sub = samples[:, ::3, ::3].astype(np.float32)
    bg = model.background[::3, ::3].astype(np.float32)
    return _robust_sd(np.stack([s - model.gain(samples[i]) * bg for i, s in enumerate(sub)]))


def _order_stats(stack: np.ndarray, ks: list, chunk: int = 1 << 14) -> list[np.ndarray]:
    """The ``k``-th smallest values (0-based) along axis 0 of a uint8 stack, for each ``k``.

    ``k`` is a number or an array of the stack's other shape (one rank per pixel). Found bit
    by bit from the top (the largest value with at most ``k`` smaller samples), in blocks of
    pixels that stay in the cache: several times faster than a median along axis 0.
    """
    n = stack.shape[0]
    flat = stack.reshape(n, -1)
    size = flat.shape[1]
    count_type = np.uint8 if n < 256 else np.uint16
    ranks = [np.broadcast_to(np.asarray(k).reshape(-1), (size,)) for k in ks]
    outs = [np.empty(size, np.uint8) for _ in ks]
    count = np.empty(min(chunk, size), count_type)
    for c0 in range(0, size, chunk):
        block = flat[:, c0 : c0 + chunk]
        m = block.shape[1]
        for rank, out in zip(ranks, outs, strict=True):
            r = rank[c0 : c0 + m]
            v = np.zeros(m, np.uint8)
            for bit in (128, 64, 32, 16, 8, 4, 2, 1):
                candidate = v | np.uint8(bit)
                np.sum(block < candidate, axis=0, dtype=count_type, out=count[:m])
                v = np.where(count[:m] <= r, candidate, v)
            out[c0 : c0 + m] = v
    return [o.reshape(stack.shape[1:]) for o in outs]


def _median(samples: np.ndarray) -> np.ndarray:
    """Per-pixel median of a uint8 stack, truncated to uint8 (``np.median(..., axis=0)``)."""
    n = samples.shape[0]
    lo, hi = _order_stats(samples, [(n - 1) // 2, n // 2])
    return ((lo.astype(np.uint16) + hi) >> 1).astype(np.uint8)


_FLOOR_RANK = 2
"""The floor is looked for from the third brightest (``dark-on-light``) or third darkest
(``light-on-dark``) sample of a pixel: a light part of a passing animal (a wing) rarely
covers the same pixel in three samples."""

_FLOOR_MORE = 4
"""Where an animal rested, the floor is re-estimated from this many times the samples: the
floor under it shows only in the frames before it came and after it left, which may be few."""


_FLOOR_REACH = 8
"""Pixels this close to where the samples show a resting animal are checked with more samples."""


def _floor(path, samples: np.ndarray, bg: np.ndarray, polarity: str, n_agents: int) -> np.ndarray:
    """The arena floor where the median holds an animal that rested in most samples.

    Animals only darken (``dark-on-light``) or lighten (``light-on-dark``) the floor, so the
    floor is at the bright (dark) end of a pixel's samples: the *edge*, the third brightest
    (darkest) sample. Where the edge is brighter (darker) than the median by more than the
    noise allows, the median is an animal's. There (and within :data:`_FLOOR_REACH` px, where
    the floor was seen too rarely among the first samples to show), the background becomes
    the median of the samples near the edge (within that tolerance): the floor, seen in the
    frames before the animal came or after it left. Elsewhere the median is kept.

    When that region is at least half an animal (a whole animal rested), the floor is taken
    from :data:`_FLOOR_MORE` times the samples, read again from ``path``: under an animal
    that rested for most of the video it shows in few frames. A smaller region (part of an
    animal that kept still, 630 px of a 3270 px fly on ``fly_pair_3000``) uses the first
    samples: reading more would cost more than the rest of the background fit.
    """
    k = samples.shape[0]
    sign = 1 if polarity == "dark-on-light" else -1
    noise = _robust_sd(samples[:, ::3, ::3].astype(np.int16) - bg[::3, ::3].astype(np.int16))
    tol = max(6.0 * noise, 6.0)

    def edge_of(stack: np.ndarray) -> np.ndarray:
        n = stack.shape[0]
        rank = min(_FLOOR_RANK, (n - 1) // 2)
        (edge,) = _order_stats(stack, [n - 1 - rank if sign > 0 else rank])
        return edge

    hidden = sign * (edge_of(samples).astype(np.int16) - bg.astype(np.int16)) > tol
    if not hidden.any():
        return bg
    region = cv2.dilate(hidden.view(np.uint8), _disk(_FLOOR_REACH)) > 0
    ys, xs = np.nonzero(region)
    # A rough animal area: the pixels a sample shows off the median, per animal.
    sub = sign * (bg[::2, ::2].astype(np.int16) - samples[:, ::2, ::2].astype(np.int16))
    animal = 4.0 * float(np.count_nonzero(sub > tol)) / (k * max(1, n_agents))
    more = samples
    if hidden.sum() >= 0.5 * animal:
        more = sample_frames(path, _FLOOR_MORE * k, gray=True)
    vals = more[:, ys, xs]
    edge = edge_of(vals)
    floor = sign * (edge.astype(np.int16) - bg[ys, xs].astype(np.int16)) > tol
    near = sign * (vals.astype(np.int16) - edge.astype(np.int16)) >= -tol
    counts = near.sum(axis=0)
    # The floor samples first: far (animal) samples sort after them as 255.
    lo, hi = _order_stats(np.where(near, vals, 255), [(counts - 1) // 2, counts // 2])
    out = bg.copy()
    out[ys[floor], xs[floor]] = ((lo.astype(np.uint16) + hi) >> 1)[floor]
    log.info(
        "%s: the background median holds a resting animal over %d px; took the floor there "
        "from %d frames (%d px)",
        path,
        int(hidden.sum()),
        more.shape[0],
        int(floor.sum()),
    )
    return out


def _robust_sd(residual: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of ``residual`` from its median."""
    med = np.median(residual)
    return float(1.4826 * np.median(np.abs(residual - med)))


def _deghost(samples: np.ndarray, bg: np.ndarray, model: BackgroundModel, t: float) -> np.ndarray:
    """Median of the samples leaving out each sample's (dilated) foreground pixels."""
    kernel = _disk(3)
    fgs = []
    for s in samples:
        fg = cv2.threshold(model.difference(s), 0.5 * t, 255, cv2.THRESH_BINARY)[1]
        fgs.append(cv2.dilate(fg, kernel) > 0)
    fg = np.stack(fgs)
    touched = fg.any(axis=0)
    if not touched.any():
        return bg
    ys, xs = np.nonzero(touched)
    left_out = fg[:, ys, xs]
    counts = samples.shape[0] - left_out.sum(axis=0)
    # Pixels covered in (nearly) every sample keep the plain median.
    ok = counts >= max(3, samples.shape[0] // 5)
    ys, xs, counts, left_out = ys[ok], xs[ok], counts[ok], left_out[:, ok]
    vals = samples[:, ys, xs]
    vals[left_out] = 255  # sorts after (or ties with) every kept value
    lo, hi = _order_stats(vals, [(counts - 1) // 2, counts // 2])
    total = lo.astype(np.uint16) + hi
    half = total >> 1
    out = bg.copy()
    # The mean of the two middle values, rounded half to even (as numpy rounds).
    out[ys, xs] = half + (total & half & 1)
    return out


def _learn_area(model: BackgroundModel, samples: np.ndarray, n_agents: int, path) -> float:
    """Median blob area in samples where the ``n_agents`` largest blobs look like single animals."""
    model.animal_area = 1.0  # while learning, only specks of a few pixels are noise
    per_sample = []
    for s in samples:
        areas = sorted((b.area for b in model.blobs(s)), reverse=True)
        if areas:
            per_sample.append(areas)
    if not per_sample:
        raise SegmentError(
            f"{path}: no foreground in {len(samples)} frames sampled across the video "
            f"(polarity {model.polarity}, threshold {model.threshold:.1f}): check that animals "
            "are visible and move, or set stages.segment polarity / threshold"
        )
    good = []
    for areas in per_sample:
        top = areas[:n_agents]
        # n separate animals have similar areas; a merged pair or a speck breaks the pattern.
        if len(top) == n_agents and top[-1] >= 0.4 * top[0]:
            good.extend(top)
    if good:
        return float(np.median(good))
    log.warning(
        "%s: no sampled frame shows %d separate animals; estimating the animal area from the "
        "largest blob",
        path,
        n_agents,
    )
    return float(np.median([a[0] for a in per_sample])) / max(1, n_agents)
