"""The heading is resolved on the body core, so spread wings do not turn head and tail.

The world: one bright elongated body walking along its own axis, with two faint wings spread
across it, so that the whole mask is longest *across* the body. The mask's ellipse then points
90 degrees off; the core's ellipse (the strong-contrast pixels) points along the body.
"""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from stages.segment.measure import TrackRows, contrast_core, core_shape, measure
from tests.stages.test_segment import run_segment, write_frames, write_project

N = 40
SIZE = 160
DIRECTION = np.deg2rad(30.0)  # the way the body points and walks


def _fly(t: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``t`` (uint8) and its mask (body and wings)."""
    img = np.full((SIZE, SIZE), 20, np.uint8)
    cx = 45 + 2.0 * t * np.cos(DIRECTION)
    cy = 50 + 2.0 * t * np.sin(DIRECTION)
    deg = float(np.rad2deg(DIRECTION))
    wings = np.zeros_like(img)
    for side in (-1, 1):  # wings spread sideways from the body, 3 to 17 px off its axis
        wx = cx + side * 10 * np.cos(DIRECTION + np.pi / 2)
        wy = cy + side * 10 * np.sin(DIRECTION + np.pi / 2)
        cv2.ellipse(wings, (round(wx), round(wy)), (7, 10), deg + 90, 0, 360, 255, -1)
    img[wings > 0] = 90
    body = np.zeros_like(img)
    cv2.ellipse(body, (round(cx), round(cy)), (13, 4), deg, 0, 360, 255, -1)
    img[body > 0] = 230
    return img, (wings > 0) | (body > 0)


@pytest.fixture(scope="module")
def winged(tmp_path_factory):
    root = tmp_path_factory.mktemp("winged")
    frames, masks = zip(*(_fly(t) for t in range(N)), strict=True)
    return root, write_frames(root / "frames", np.stack(frames)), np.stack(masks)


def _facing(heading: np.ndarray) -> np.ndarray:
    """Share of frames whose heading is within 30 degrees of the body's direction."""
    return float(np.mean(np.cos(heading - DIRECTION) > np.cos(np.deg2rad(30))))


def test_the_mask_axis_is_across_the_body_and_the_core_axis_along_it(winged):
    _, video, masks = winged
    img, mask = _fly(5)
    whole = measure(mask)
    core = core_shape(mask, img > 150)
    assert core is not None
    assert abs(np.cos(whole.angle - DIRECTION)) < 0.3  # the wings win the whole mask
    assert np.cos(core.angle - DIRECTION) ** 2 > 0.95
    assert core.major / core.minor > 2.5


@pytest.mark.parametrize("axis, facing", [("core", 1.0), ("mask", 0.0)])
def test_background_method_heading_follows_the_core(winged, tmp_path, axis, facing):
    _, video, _ = winged
    project = write_project(
        tmp_path,
        {"v": video},
        agents=1,
        segment={"threshold": 120, "low_threshold": 30, "heading_axis": axis},
    )
    _, out = run_segment(project)

    tracks = pq.read_table(out / "v.tracks.parquet").to_pandas()
    assert len(tracks) == N and (tracks["area"] > 300).all()  # wings are in the masks
    assert _facing(tracks["heading"].to_numpy()) == facing


def test_imported_masks_resolve_the_heading_on_the_frames_core(winged, tmp_path):
    _, video, masks = winged
    labels = write_frames(tmp_path / "labels", masks.astype(np.uint8))
    project = write_project(
        tmp_path, {"v": video}, agents=1, segment={"method": "label-png", "source": str(labels)}
    )
    _, out = run_segment(project)

    tracks = pq.read_table(out / "v.tracks.parquet").to_pandas()
    assert _facing(tracks["heading"].to_numpy()) == 1.0
    # The tracks' ellipse columns still describe the whole mask.
    assert np.all(np.abs(np.cos(tracks["angle"].to_numpy() - DIRECTION)) < 0.3)


def test_contrast_core_finds_dark_and_light_bodies():
    img, mask = _fly(0)
    light = contrast_core(mask, img)
    assert light.sum() < 0.6 * mask.sum() and (img[light] == 230).all()
    dark = 255 - img
    assert (contrast_core(mask, dark) == light).all()
    assert (contrast_core(mask, dark, "dark-on-light") == light).all()
    with pytest.raises(ValueError, match="differ"):
        contrast_core(mask, img[1:])


def test_a_small_core_falls_back_to_the_mask():
    mask = np.zeros((40, 40), bool)
    mask[10:30, 5:35] = True
    speck = np.zeros_like(mask)
    speck[20, 20] = True
    assert core_shape(mask, speck) is None
    rows = TrackRows("v")
    shape = measure(mask)
    for t in range(3):
        rows.add(t, 1, shape, 1.0, 0, axis=None)
    assert np.isfinite(rows.table().column("heading").to_numpy()).all()
