"""Splitting a shared blob, and revisiting identities after agents shared one (relink)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.segment.background import Blob
from stages.segment.tracking.blobs import split_gmm
from stages.segment.tracking.relink import _feature_scales, relink
from stages.segment.tracking.tracker import _pixel_cov

H, W = 80, 140


def _full(part, shape=(H, W)) -> np.ndarray:
    out = np.zeros(shape, bool)
    out[part.y0 : part.y0 + part.mask.shape[0], part.x0 : part.x0 + part.mask.shape[1]] = part.mask
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_split_fits_the_bodies_and_gives_each_tail_to_its_own_body():
    a = np.zeros((H, W), np.uint8)
    b = np.zeros((H, W), np.uint8)
    cv2.ellipse(a, (50, 40), (20, 9), 0, 0, 360, 1, -1)
    cv2.line(a, (30, 40), (4, 62), 1, 2)  # a long thin tail, away from the other body
    cv2.ellipse(b, (89, 40), (20, 9), 0, 0, 360, 1, -1)  # touching the first body
    cv2.line(b, (109, 40), (136, 18), 1, 2)
    b[a > 0] = 0
    a, b = a > 0, b > 0
    blob = Blob(0, 0, a | b)
    body = np.zeros((H, W), np.uint8)
    cov = _pixel_cov(cv2.ellipse(body, (50, 40), (20, 9), 0, 0, 360, 1, -1) > 0)
    agents = [(1, 52.0, 40.0, cov, cov), (2, 87.0, 40.0, cov, cov)]
    fitted, _ = split_gmm(blob, 0, agents, thin_radius=2)
    got = {p.owner: _full(p) for p in fitted}
    assert _iou(got[1], a) > 0.98 and _iou(got[2], b) > 0.98
    assert not (got[1] & got[2]).any() and ((got[1] | got[2]) == (a | b)).all()
    # Fitted to every pixel, the tails pull the mixture and the boundary into the bodies.
    plain, _ = split_gmm(blob, 0, agents, thin_radius=0)
    assert _iou(_full(next(p for p in plain if p.owner == 1)), a) < 0.96


def _episode_tracks(n_frames=100, start=40, end=59, seed=0):
    """Two agents walking apart along y, sharing a blob in frames start..end."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames, dtype=float)
    cx = np.stack([50 + 0.5 * t, 50 + 0.5 * t], axis=1) + rng.normal(0, 0.3, (n_frames, 2))
    cy = np.stack([np.full(n_frames, 40.0), np.full(n_frames, 80.0)], axis=1)
    groups = np.full((n_frames, 2), -1)
    groups[start : end + 1] = 0
    return cx, cy, groups


def test_relink_leaves_same_looking_animals_alone():
    # Area, brightness and length differ by posture noise only: matching on them would
    # swap identical animals at random after every encounter.
    rng = np.random.default_rng(1)
    cx, cy, groups = _episode_tracks()
    feats = np.stack(
        [rng.normal(500, 40, (100, 2)), rng.normal(90, 4, (100, 2)), rng.normal(40, 3, (100, 2))],
        axis=2,
    )
    scale, informative = _feature_scales(feats, groups < 0, 25)
    assert not informative.any()
    for seed in range(5):
        feats = np.random.default_rng(seed).normal(500, 40, (100, 2, 1))
        mapping, swaps, _ = relink(cx, cy, feats, groups, 20.0)
        assert swaps == [] and (mapping == np.arange(2)).all()


def test_relink_undoes_a_swap_where_it_happened_inside_the_episode():
    # A black and a white animal: the tracker swapped their slots at frame 50, inside a
    # 20-frame episode of one shared blob; brightness says so frame by frame.
    rng = np.random.default_rng(2)
    cx, cy, groups = _episode_tracks()
    bright = np.stack([rng.normal(40, 3, 100), rng.normal(200, 3, 100)], axis=1)
    area = rng.normal(500, 40, (100, 2))
    feats = np.stack([area, bright], axis=2)
    feats[50:] = feats[50:, ::-1]
    cx[50:], cy[50:] = cx[50:, ::-1], cy[50:, ::-1]
    _, informative = _feature_scales(feats, groups < 0, 25)
    assert list(informative) == [False, True]
    mapping, swaps, _ = relink(cx, cy, feats, groups, 20.0)
    assert swaps == [(50, (1, 0))]
    assert (mapping[:50] == [0, 1]).all() and (mapping[50:] == [1, 0]).all()
    final = np.empty((100, 2))
    np.put_along_axis(final, mapping, feats[:, :, 1], axis=1)  # final slot of each reading
    assert (final[:, 0] < 100).all() and (final[:, 1] > 100).all()


@pytest.mark.parametrize("swapped", [True, False])
def test_relink_uses_motion_across_a_short_crossing(swapped):
    # Identical animals cross head on; a 4-frame merge; only their motion tells them apart.
    n = 64
    t = np.arange(n, dtype=float)
    cx = np.stack([10 + 5 * t, 330 - 5 * t], axis=1)  # they meet at frame 32
    cy = np.full((n, 2), 50.0)
    groups = np.full((n, 2), -1)
    groups[30:34] = 0
    if swapped:
        cx[34:] = cx[34:, ::-1]
    feats = np.random.default_rng(3).normal(500, 40, (n, 2, 1))
    mapping, swaps, _ = relink(cx, cy, feats, groups, 10.0)
    if swapped:
        assert swaps == [(34, (1, 0))] and (mapping[34:] == [1, 0]).all()
    else:
        assert swaps == [] and (mapping == [0, 1]).all()


def _long_merge(out_a, out_b, n=120, start=40, end=79):
    """Two same-look animals walk in, share a blob for 40 frames, and walk out from there.

    Before the merge they come down x side by side (y 40 and 60); after it, slot 0 leaves
    from ``out_a`` and slot 1 from ``out_b`` (their first positions alone), both walking on.
    """
    t = np.arange(n, dtype=float)
    cx = np.empty((n, 2))
    cy = np.empty((n, 2))
    cx[:start] = (60 + t[:start, None] - start) * np.ones(2)
    cy[:start] = [40.0, 60.0]
    cx[start : end + 1] = cx[start - 1]
    cy[start : end + 1] = cy[start - 1]
    for s, (x, y) in enumerate((out_a, out_b)):
        cx[end + 1 :, s] = x + t[: n - end - 1]
        cy[end + 1 :, s] = y
    groups = np.full((n, 2), -1)
    groups[start : end + 1] = 0
    feats = np.random.default_rng(4).normal(500, 40, (n, 2, 1))
    return cx, cy, feats, groups


def test_relink_flags_a_long_merge_that_no_cue_decides():
    # Same look, and they come out far from where they went in, side by side: the slots are
    # kept (no guess) and the frames from the merge to the first one apart are doubtful.
    cx, cy, feats, groups = _long_merge((110.0, 52.0), (110.0, 48.0))
    mapping, swaps, doubtful = relink(cx, cy, feats, groups, 20.0)
    assert swaps == [] and (mapping == np.arange(2)).all()
    assert doubtful[40:81].all() and not doubtful[:40].any() and not doubtful[81:].any()


def test_relink_trusts_animals_that_come_out_where_they_went_in():
    # A long rest in contact: nobody moved, so no other reading is close.
    cx, cy, feats, groups = _long_merge((60.0, 40.5), (60.0, 59.5))
    mapping, swaps, doubtful = relink(cx, cy, feats, groups, 20.0)
    assert swaps == [] and (mapping == np.arange(2)).all() and not doubtful.any()


def test_relink_doubts_a_rest_in_contact_in_which_one_animal_was_mostly_hidden():
    # The same rest, but for 3 frames one animal shows 45% of its body (under the other):
    # they may have traded places there, so coming out where they went in confirms nothing.
    cx, cy, feats, groups = _long_merge((60.0, 40.5), (60.0, 59.5))
    areas = np.full(cx.shape, 500.0)
    kept = relink(cx, cy, feats, groups, 20.0, areas=areas)
    assert not kept[2].any()
    areas[55:58, 1] = 225.0
    mapping, swaps, doubtful = relink(cx, cy, feats, groups, 20.0, areas=areas)
    assert swaps == [] and (mapping == np.arange(2)).all()
    assert doubtful[40:81].all() and not doubtful[:40].any() and not doubtful[81:].any()
    # Only the member that shrank counts: its share must fall under ``still_area``.
    areas[55:58, 1] = 325.0
    assert not relink(cx, cy, feats, groups, 20.0, areas=areas)[2].any()


def test_relink_restores_same_look_animals_of_different_size_after_a_long_merge():
    # A small and a large animal of one colour pile up for 40 frames and come out with their
    # slots swapped by the tracker: their size, learned from the frames each was alone,
    # restores them. The merge is too long for motion, and they come out displaced.
    cx, cy, _, groups = _long_merge((110.0, 52.0), (110.0, 48.0))
    rng = np.random.default_rng(5)
    n = len(cx)
    area = np.stack([rng.normal(350, 10, n), rng.normal(700, 10, n)], axis=1)
    length = np.sqrt(area) * 1.8 + rng.normal(0, 0.3, (n, 2))
    bright = rng.normal(90, 2, (n, 2))
    feats = np.stack([area, bright, length], axis=2)
    feats[80:] = feats[80:, ::-1]  # the tracker swapped them where they parted
    cx[80:], cy[80:] = cx[80:, ::-1].copy(), cy[80:, ::-1].copy()
    mapping, swaps, doubtful = relink(cx, cy, feats, groups, 20.0)
    assert [s[1] for s in swaps] == [(1, 0)] and (mapping[:40] == [0, 1]).all()
    assert (mapping[80:] == [1, 0]).all() and not doubtful.any()
    final = np.empty((n, 2))
    np.put_along_axis(final, mapping, feats[:, :, 0], axis=1)
    assert (final[:, 0] < 500).all() and (final[:, 1] > 500).all()


def _side_by_side_clip(n=70, start=15, end=54, axes=((18, 8), (18, 8))):
    """Two dark ellipses that walk right; pressed side by side (one blob) in start..end.

    Apart they walk 30 px above and below the contact rows. ``axes``: semi-axes of each.
    """
    rng = np.random.default_rng(0)
    frames = np.zeros((n, 128, 160, 3), np.uint8)
    for t in range(n):
        img = np.full((128, 160), 170.0)
        pressed = start <= t <= end
        ys = (56, 56 + axes[0][1] + axes[1][1] + 1) if pressed else (34, 102)
        for (a, b), y in zip(axes, ys, strict=True):
            m = np.zeros((128, 160), np.uint8)
            cv2.ellipse(m, (round(25 + 1.5 * t), y), (a, b), 0, 0, 360, 1, -1)
            img[m > 0] = 60
        img += rng.normal(0, 3, img.shape)
        frames[t] = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return frames


def test_segment_flags_a_long_same_look_merge_uncertain(tmp_path):
    # End to end: the relinker's doubt reaches the tracks table. The two same-look animals
    # move 60 px while pressed together, so neither motion nor stillness checks their slots.
    import pyarrow.parquet as pq

    from stages.segment import UNCERTAIN
    from tests.stages.test_segment import run_segment, write_frames, write_project

    folder = write_frames(tmp_path / "frames", _side_by_side_clip())
    manifest, out = run_segment(write_project(tmp_path, {"v": folder}))
    tracks = pq.read_table(out / "v.tracks.parquet").to_pandas()
    doubt = tracks.assign(u=(tracks["flags"] & UNCERTAIN) > 0).groupby("frame").u.all()
    assert doubt.loc[20:50].all() and not doubt.loc[:10].any() and not doubt.loc[60:].any()
    assert manifest["info"]["relinks"] == 0
