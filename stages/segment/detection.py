"""What the two passes of ``method: background`` share: the model, a segment's shape, two checks.

The tracked pass (:func:`stages.segment.run.segment_video`) and the frame-by-frame pass
(:func:`stages.segment.framewise.segment_video_framewise`) fit the same background model from
the stage's settings (:func:`fit_model`), measure a detected segment the same way
(:func:`segment_shape`), and check what they found the same way: the blobs per frame against
the project's ``agents`` (:func:`check_agent_count`) and a pass that found no animal at all
(:func:`no_animal_error`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.video import source_range
from stages.segment import SegmentConfig
from stages.segment.background import BackgroundModel, SegmentError, fit_background
from stages.segment.measure import core_shape, measure

# The agent-count warning has always been logged as the stage function's (the CLI prints
# the logger's name, and users and tests pick the stage's warnings by it).
log = logging.getLogger("stages.segment.run")

MIN_FRAMES = 3  # the fewest frames a background model can be learnt from


def fit_model(
    path, length: int, n_agents: int, config: SegmentConfig, roi_mask: Path | None
) -> BackgroundModel:
    """The background model of a video of ``length`` frames, with the stage's settings.

    Raises :class:`SegmentError` for a video too short to hold a background (a median of one
    or two frames is those frames: every animal would be background).
    """
    if 0 < length < MIN_FRAMES:
        raise SegmentError(
            f"{path}: the video is too short for method 'background' ({length} frame(s); a "
            f"background model needs at least {MIN_FRAMES} frames in which the animals move)"
        )
    background_from = path
    if config.background_scope == "file":  # a frame range's whole file
        background_from = source_range(path)[0]
    return fit_background(
        background_from,
        n_agents,
        method=config.background,
        n_samples=config.background_frames,
        polarity=config.polarity,
        threshold=config.threshold,
        low_threshold=config.low_threshold,
        fill_holes=config.fill_holes,
        edge_fraction=config.edge_fraction,
        gain_compensation=config.gain_compensation,
        open_radius=config.open_radius,
        close_radius=config.close_radius,
        roi=config.roi,
        roi_mask=roi_mask,
        animal_area=config.animal_area,
        min_area_fraction=config.min_area_fraction,
    )


def segment_shape(seg, fore, heading_axis: str):
    """The :class:`Shape` of one detected segment and, with ``heading_axis: core``, the axis
    of its body core (``None`` otherwise)."""
    shape = measure(seg.mask, seg.x0, seg.y0)
    if heading_axis != "core":
        return shape, None
    y1, x1 = seg.y0 + seg.mask.shape[0], seg.x0 + seg.mask.shape[1]
    return shape, core_shape(seg.mask, fore.seeds(seg.x0, seg.y0, x1, y1), seg.x0, seg.y0)


def no_animal_error(path, n_frames: int, model: BackgroundModel) -> SegmentError:
    """The error of a pass that found no animal in any frame, with the settings to change."""
    return SegmentError(
        f"{path}: no animal found in any of {n_frames} frames (polarity "
        f"{model.polarity}, threshold {model.threshold:.1f}, animal area "
        f"{model.animal_area:.0f} px): set stages.segment polarity / threshold / roi"
    )


def check_agent_count(detected: list[int], n_agents: int, mode: str, path) -> None:
    """Warn when the blobs found per frame disagree with the project's ``agents``.

    Touching animals share a blob, so fewer blobs than agents in some frames is normal; but
    more blobs than agents in a typical frame, or (``agents_mode: fixed``) fewer in nearly
    every frame, means the count is wrong for this video (or the segmentation is).
    """
    counts = np.asarray(detected)
    typical, high = float(np.median(counts)), int(np.percentile(counts, 95))
    if typical > n_agents:
        log.warning(
            "%s: a typical frame has %g separate foreground blobs, but the project has "
            "agents: %d; check agents (or the segment threshold / min_area_fraction)",
            path,
            typical,
            n_agents,
        )
    elif mode == "fixed" and high < n_agents:
        log.warning(
            "%s: at most %d foreground blob(s) in 95%% of frames, but the project has "
            "agents: %d; check agents (or use agents_mode: variable)",
            path,
            high,
            n_agents,
        )
