"""Animals that rest for most of a video: found while they rest, no ghost once they leave.

The synthetic mice hold still for two thirds of the clip (the start and middle thirds, or
the middle and end), so most background samples show them at their resting spot: the plain
median holds them there (issue 15).
"""

from __future__ import annotations

import numpy as np
import pytest

from bkind.project import Runner, load_project
from evaluation.identity import mask_metrics
from pipeline.masks import read_masks


@pytest.mark.parametrize("rest", [("start", "middle"), ("middle", "end")])
def test_resting_animals_are_found_and_leave_no_ghost(tmp_path, rest):
    synth = pytest.importorskip("evaluation.synth")
    cfg = synth.SynthConfig(
        agents=2, frames=300, videos=2, width=192, height=192, seed=4, rest=rest
    )
    world = synth.World(cfg, 0)
    project = load_project(synth.make_dataset(tmp_path, cfg))
    runner = Runner(project)
    video = project.videos[0]
    manifest = runner.run_unit(runner.stages["segment"], video.id)
    out = project.workdir / "segment"
    m = mask_metrics(out / f"{video.id}.masks.parquet", video.masks_gt, 2)
    assert m.id_switches == 0 and m.idf1 >= 0.95, m
    own = np.stack([m.per_frame_iou[:, g - 1, m.mapping[g] - 1] for g in (1, 2)], axis=1)
    held = world.resting
    assert held.sum() >= 200
    # Found while resting: each mouse's mask matches it in (nearly) every resting frame.
    assert (own[held] >= 0.5).mean() >= 0.99, own[held].mean(axis=0)
    assert own[held].mean() >= 0.8
    # No ghost: while they move, no mask pixel lies on a resting spot the mice have left.
    _, pred = read_masks(out / f"{video.id}.masks.parquet")
    _, gt = read_masks(video.masks_gt)
    spot = gt[np.flatnonzero(held)[0]] > 0
    for t in np.flatnonzero(~held):
        stray = (pred[t] > 0) & spot & (gt[t] == 0)
        assert stray.sum() < 0.05 * spot.sum(), (t, stray.sum())
    assert "warning" not in manifest["info"], manifest["info"]["warning"]


def test_a_long_rest_does_not_make_posture_noise_look_like_identity():
    # Two same-size animals rest (a held frame) for 200 frames, then walk for 100 and share
    # a blob for 13 of them. At rest their area does not drift at all: counted, those frames
    # made a 20 px area difference look like 8 drifts and the relinker swapped the animals
    # on posture noise after the touch (the shared fly video with a held start: identity
    # consistency 0.896).
    from stages.segment.tracking.relink import _feature_scales, relink

    rng = np.random.default_rng(0)
    n, rest = 300, 200
    t = np.arange(n, dtype=float)
    walk = np.clip(t - rest, 0, None)
    cx = np.stack([50 + 0.8 * walk, 50 + 0.8 * walk], axis=1)
    cy = np.stack([np.full(n, 40.0), np.full(n, 80.0)], axis=1)
    area = np.stack([rng.normal(500, 20, n), rng.normal(520, 20, n)], axis=1)
    area[:rest] = area[0]
    area[263:] += [15, -15]  # posture: after the touch the smaller one looks bigger
    feats = area[:, :, None]
    groups = np.full((n, 2), -1)
    groups[250:263] = 0
    moved = np.zeros((n, 2), bool)
    moved[25:] = np.hypot(cx[25:] - cx[:-25], cy[25:] - cy[:-25]) >= 0.1 * 20.0
    _, informative = _feature_scales(feats, groups < 0, 25, moved)
    assert not informative.any()
    mapping, swaps, _ = relink(cx, cy, feats, groups, 20.0)
    assert swaps == [] and (mapping == np.arange(2)).all()
