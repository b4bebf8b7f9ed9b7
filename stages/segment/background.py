"""Background model and foreground blobs for ``method: background``.

The model is fitted once per video from frames sampled across it (:func:`fit_background`):
the per-pixel median is the background (animals move, so each pixel shows the arena in most
samples), the polarity is the sign of difference with the stronger tail, the threshold is
Otsu's on the sampled differences (never below a noise floor), and the typical area of one
animal is the median blob area in samples that show the expected number of separate blobs.

Per frame, :meth:`BackgroundModel.blobs` thresholds the difference at full resolution, finds
candidate regions on a coarse copy (connected components on a megapixel image cost more than
everything else), and does the morphology and the exact components inside those regions only.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.video import sample_frames

log = logging.getLogger(__name__)


_KERNEL3_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


class SegmentError(ValueError):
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
        ys, xs = np.nonzero(self.mask)
        self.area = int(len(xs))
        self.cx = float(xs.mean()) + self.x0 if self.area else float("nan")
        self.cy = float(ys.mean()) + self.y0 if self.area else float("nan")

    @property
    def x1(self) -> int:
        return self.x0 + self.mask.shape[1]

    @property
    def y1(self) -> int:
        return self.y0 + self.mask.shape[0]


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
        # Candidate regions are found on a copy about 128 px across.
        self._scale = max(1, min(self.height, self.width) // 128)
        # Gain is measured on a regular grid of about 2000 pixels: a strided view is much
        # cheaper to read than a scattered sample, and animals cover as few of its points.
        self._gain_step = (max(1, self.height // 45), max(1, self.width // 45))
        self._bg_grid = None
        if self.background is not None:
            sy, sx = self._gain_step
            self._bg_grid = self.background[::sy, ::sx].astype(np.float32) + 1.0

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
        bg = self.background
        g = self.gain(gray)
        if abs(g - 1.0) > 0.004:
            bg = cv2.convertScaleAbs(bg, alpha=g)
        if self.polarity == "light-on-dark":
            return cv2.subtract(gray, bg)
        return cv2.subtract(bg, gray)

    def _check(self, gray: np.ndarray) -> None:
        if gray.shape != (self.height, self.width):
            raise SegmentError(
                f"frame is {gray.shape[1]}x{gray.shape[0]}, the background model is "
                f"{self.width}x{self.height}"
            )

    def foreground(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Seed (high) and grow (low) binary masks (0/255 uint8) in the ROI, and the contrast."""
        self._check(gray)
        if self.mog2 is not None:
            fg = self.mog2.apply(gray)
            high = cv2.threshold(fg, 127, 255, cv2.THRESH_BINARY)[1]
            low, diff = high, None
        else:
            diff = self.difference(gray)
            high = cv2.threshold(diff, self.threshold, 255, cv2.THRESH_BINARY)[1]
            low_t = self.threshold if self.low_threshold is None else self.low_threshold
            low = high
            if low_t < self.threshold:
                low = cv2.threshold(diff, low_t, 255, cv2.THRESH_BINARY)[1]
        if self.roi is not None:
            high = cv2.bitwise_and(high, self.roi)
            low = cv2.bitwise_and(low, self.roi)
        return high, low, diff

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
            keep = np.zeros(n, bool)
            keep[np.unique(lab[seeds > 0])] = True
            keep[0] = False
            fg = np.where(keep[lab], 255, 0).astype(np.uint8)
        if diff is not None and self.edge_fraction > 0:
            # Peel the outer ring where the contrast has not reached half its nearby maximum:
            # the blur halo of a bold edge (a global low threshold cannot tell it from a
            # faint part). Only boundary pixels are tested, so faint parts stay attached.
            ring = cv2.subtract(fg, cv2.erode(fg, _KERNEL3_CROSS))
            local = cv2.dilate(diff, self._edge_kernel)
            weak = diff.astype(np.float32) < self.edge_fraction * local.astype(np.float32)
            fg = np.where((ring > 0) & weak, 0, fg).astype(np.uint8)
        if self._close is not None:
            fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, self._close)
        if self.fill_holes:
            fg = _fill_holes(fg)
        return fg

    def blobs_from_foreground(
        self, high: np.ndarray, low: np.ndarray | None = None, diff: np.ndarray | None = None
    ) -> list[Blob]:
        """Blobs above the noise area from seed and grow masks (see the class docstring)."""
        low = high if low is None else low
        out = []
        min_area = self.min_area
        for x0, y0, x1, y1 in self._candidates(high):
            d = None if diff is None else diff[y0:y1, x0:x1]
            crop = self._grow(high[y0:y1, x0:x1], low[y0:y1, x0:x1], d)
            n, lab, stats, _ = cv2.connectedComponentsWithStats(crop, connectivity=8)
            for k in range(1, n):
                if stats[k, cv2.CC_STAT_AREA] < min_area:
                    continue
                bx, by, bw, bh = stats[k, :4]
                mask = lab[by : by + bh, bx : bx + bw] == k
                out.append(Blob(x0 + int(bx), y0 + int(by), mask))
        return out

    def blobs(self, gray: np.ndarray) -> list[Blob]:
        """Foreground blobs of one grayscale frame."""
        return self.blobs_from_foreground(*self.foreground(gray))


def _fill_holes(fg: np.ndarray) -> np.ndarray:
    """Fill background regions of a binary image that do not touch its border."""
    h, w = fg.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = fg
    mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(padded, mask, (0, 0), 255)
    holes = padded[1:-1, 1:-1] == 0
    if holes.any():
        fg = fg.copy()
        fg[holes] = 255
    return fg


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
    sub = samples[:, ::2, ::2].astype(np.int16) - background[::2, ::2].astype(np.int16)
    # The animals are the strong tail of the difference; noise is symmetric.
    pos = float(np.percentile(np.maximum(sub, 0), 99.9))
    neg = float(np.percentile(np.maximum(-sub, 0), 99.9))
    return "light-on-dark" if pos >= neg else "dark-on-light"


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
    a first threshold; the median again, leaving out each sample's foreground (so an animal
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
    bg = np.median(samples, axis=0).astype(np.uint8)
    if polarity == "auto":
        polarity = _auto_polarity(samples, bg)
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
    res = np.stack([s - model.gain(samples[i]) * bg for i, s in enumerate(sub)])
    med = np.median(res)
    return float(1.4826 * np.median(np.abs(res - med)))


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
    vals = samples[:, ys, xs].astype(np.float32)
    vals[fg[:, ys, xs]] = np.nan
    counts = np.isfinite(vals).sum(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: handled below
        med = np.nanmedian(vals, axis=0)
    # Pixels covered in (nearly) every sample keep the plain median.
    ok = counts >= max(3, samples.shape[0] // 5)
    out = bg.copy()
    out[ys[ok], xs[ok]] = np.clip(np.round(med[ok]), 0, 255).astype(np.uint8)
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
