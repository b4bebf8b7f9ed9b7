"""Letterbox and crop geometry: points and covariances map exactly both ways."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.discover.geometry import (
    Affine,
    agent_crop,
    crop_affine,
    letterbox_affine,
    letterbox_image,
    mask_pose,
    reduce_frame,
    warp_image,
)


def _blob(h: int, w: int, x: float, y: float, sigma: float = 2.0) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    return np.repeat((g * 255).round().astype(np.uint8)[..., None], 3, axis=2)


def _centroid(img: np.ndarray) -> np.ndarray:
    g = img[..., 0].astype(np.float64)
    yy, xx = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    return np.array([(g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()])


@pytest.mark.parametrize("keep_aspect", [True, False])
def test_letterbox_image_matches_its_affine_and_inverts(keep_aspect):
    h, w, size = 90, 160, 64
    frame = _blob(h, w, 101.3, 37.6, sigma=4.0)
    img, affine = letterbox_image(frame, size, keep_aspect)
    assert img.shape == (size, size, 3)
    expected = affine.apply(np.array([101.3, 37.6]))
    assert np.allclose(_centroid(img), expected, atol=0.15)
    back = affine.inverse().apply(expected)
    assert np.allclose(back, [101.3, 37.6], atol=1e-9)
    if keep_aspect:  # the padding rows are empty and the scale is isotropic
        assert img[:8].max() == 0 and img[-8:].max() == 0
        a = affine.linear
        assert np.isclose(a[0, 0], a[1, 1], rtol=0.01) and a[0, 1] == 0


def test_letterbox_affine_maps_frame_corners_to_input_edges():
    affine = letterbox_affine(200, 100, 64)
    # pixel-edge corners (-0.5, -0.5) and (199.5, 99.5) land on the edges of the resized area
    tl, br = affine.apply(np.array([[-0.5, -0.5], [199.5, 99.5]]))
    assert np.allclose(tl, [-0.5, 15.5]) and np.allclose(br, [63.5, 47.5])


@pytest.mark.parametrize("theta", [0.0, 0.4, -1.2, np.pi / 2])
def test_crop_rotation_aligns_the_major_axis_and_round_trips(theta):
    h = w = 200
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, (120, 90), (40, 12), np.degrees(theta), 0, 360, 1, -1)
    labels = mask.copy()
    pose = mask_pose(mask == 1)
    assert pose is not None
    assert np.allclose([pose.cx, pose.cy], [120, 90], atol=0.5)
    assert abs(np.sin(pose.theta - theta)) < 0.02  # the axis, up to a half turn
    frame = np.repeat(mask[..., None] * 200, 3, axis=2).astype(np.uint8)
    img, own, affine = agent_crop(frame, labels, 1, pose, 100.0, 64, "major_axis")
    crop_pose = mask_pose(own == 1)
    assert abs(np.sin(crop_pose.theta)) < 0.03  # horizontal in the crop
    assert np.allclose([crop_pose.cx, crop_pose.cy], [31.5, 31.5], atol=0.6)
    pts = np.random.default_rng(0).uniform(0, 200, (20, 2))
    assert np.allclose(affine.inverse().apply(affine.apply(pts)), pts, atol=1e-9)


def test_isolate_paints_the_other_agent_with_the_background():
    h = w = 120
    labels = np.zeros((h, w), np.uint8)
    cv2.ellipse(labels, (60, 60), (20, 6), 0, 0, 360, 1, -1)
    cv2.ellipse(labels, (60, 75), (20, 6), 0, 0, 360, 2, -1)  # the neighbour, touching below
    frame = np.full((h, w, 3), 30, np.uint8)
    frame[labels == 1] = 220
    frame[labels == 2] = 180
    pose = mask_pose(labels == 1)
    plain, own, _ = agent_crop(frame, labels, 1, pose, 80.0, 64, "major_axis")
    iso, own_iso, _ = agent_crop(frame, labels, 1, pose, 80.0, 64, "major_axis", isolate=True)
    assert (own == own_iso).all()
    assert (plain == 180).all(-1).sum() > 50  # the neighbour shows in the plain crop ...
    assert not (iso == 180).all(-1).any()  # ... and not in the isolated one
    assert (iso[own == 1] == plain[own == 1]).all()  # the agent itself is untouched
    assert np.isin(iso[own == 0], [30]).mean() > 0.9  # its place is background


def test_warp_image_with_downscale_keeps_points_exact():
    h = w = 400
    frame = _blob(h, w, 250.0, 140.0, sigma=8.0)
    affine = crop_affine(260.0, 150.0, 0.7, 300.0, 48)  # shrinks 6x: area pre-reduction path
    img = warp_image(frame, affine, 48)
    assert np.allclose(_centroid(img), affine.apply(np.array([250.0, 140.0])), atol=0.2)


def test_shared_frame_reduction_gives_the_same_crops():
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (400, 420, 3), dtype=np.uint8)
    labels = np.zeros((400, 420), np.uint8)
    labels[100:160, 80:200], labels[250:320, 240:300] = 1, 2
    poses = {a: mask_pose(labels == a) for a in (1, 2)}
    alone = [agent_crop(frame, labels, a, poses[a], 150.0, 48, "major_axis") for a in (1, 2)]
    for shared in ({}, reduce_frame(frame, 150.0, 48)):
        crops = [
            agent_crop(frame, labels, a, poses[a], 150.0, 48, "major_axis", reduced=shared)
            for a in (1, 2)
        ]
        assert len(shared) == 1  # one reduction of the frame, for both agents
        for (img, own, aff), (img0, own0, aff0) in zip(crops, alone, strict=True):
            assert np.array_equal(img, img0) and np.array_equal(own, own0)
            assert np.array_equal(aff.matrix, aff0.matrix)
    assert reduce_frame(frame, 60.0, 48) == {}  # a 1.25x shrink warps the frame directly


def test_covariance_maps_like_the_points():
    rng = np.random.default_rng(1)
    cov = np.array([[9.0, 2.5], [2.5, 4.0]])
    pts = rng.multivariate_normal([50, 60], cov, size=200_000)
    affine = crop_affine(40.0, 70.0, 0.9, 80.0, 64).then(
        Affine(np.array([[1.3, 0.2, 3.0], [-0.1, 0.8, 1.0]]))
    )
    mapped = affine.apply(pts)
    assert np.allclose(np.cov(mapped.T), affine.apply_cov(cov), rtol=0.02, atol=0.02)
    back = affine.inverse().apply_cov(affine.apply_cov(cov))
    assert np.allclose(back, cov, atol=1e-9)


def test_mask_pose_of_empty_mask_is_none():
    assert mask_pose(np.zeros((10, 10), bool)) is None
