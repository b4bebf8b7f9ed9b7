import math

import numpy as np
import pandas as pd
import pytest

from evaluation.regression import (
    keypoint_matrix,
    keypoint_regression,
    mask_centroid_inputs,
    mask_ellipse_inputs,
    match_gt_agents,
)
from pipeline.masks import masks_table

PARTS = ["nose", "tail", "nose", "tail"]  # 2 agents x 2 body parts


def _linear_world(n, seed=0, n_in=6):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, size=(n, n_in))
    w = rng.normal(size=(n_in, 2 * len(PARTS)))
    return x, x @ w


def test_exact_linear_relation_scores_zero():
    x, y = _linear_world(300)
    r = keypoint_regression(x[:200], y[:200], x[200:], y[200:], (640, 480), PARTS)
    assert r.pct_mse == pytest.approx(0.0, abs=1e-12)
    assert r.pixel_error == pytest.approx(0.0, abs=1e-8)
    assert r.n_points == 100 * 4 and r.n_train == 200 and r.n_test == 100
    assert list(r.per_part.keypoint) == ["nose", "tail"]


def test_known_perturbation_gives_expected_value():
    x, y = _linear_world(300, seed=1)
    y_test = y[200:].copy()
    # the test GT is off the linear relation by (0.01, 0.02) for every point
    y_test[:, 0::2] += 0.01
    y_test[:, 1::2] += 0.02
    r = keypoint_regression(x[:200], y[:200], x[200:], y_test, (640, 480), PARTS)
    assert r.pct_mse == pytest.approx(100 * (0.01**2 + 0.02**2) / 2)
    assert r.pixel_error == pytest.approx(math.hypot(0.01 * 640, 0.02 * 480))
    # per-video pixel sizes
    size = np.tile([[100.0, 100.0]], (100, 1))
    size[:50] = [200.0, 50.0]
    r2 = keypoint_regression(x[:200], y[:200], x[200:], y_test, size, PARTS)
    expected = (50 * math.hypot(2, 1) + 50 * math.hypot(1, 2)) / 100
    assert r2.pixel_error == pytest.approx(expected)
    assert r2.pct_mse == pytest.approx(r.pct_mse)


def test_perturbation_of_one_part_shows_in_per_part_table():
    x, y = _linear_world(300, seed=2)
    y_test = y[200:].copy()
    y_test[:, 2] += 0.1  # x of tail, agent 1
    r = keypoint_regression(x[:200], y[:200], x[200:], y_test, (1, 1), PARTS)
    part = r.per_part.set_index("keypoint")
    assert part.loc["nose", "pct_mse"] == pytest.approx(0.0, abs=1e-12)
    # tail: half of its points are off by 0.1 in x
    assert part.loc["tail", "pct_mse"] == pytest.approx(100 * 0.5 * 0.01 / 2)
    assert r.pct_mse == pytest.approx(100 * 0.25 * 0.01 / 2)


def test_missing_gt_leaves_out_only_that_output():
    x, y = _linear_world(300, seed=3)
    y = y.copy()
    # GT misses point 0 in 80% of train frames and point 3 in half the test frames
    y[:160, 0:2] = np.nan
    y[200:250, 6] = np.nan  # only x missing: the point counts as missing
    r = keypoint_regression(x[:200], y[:200], x[200:], y[200:], (640, 480), PARTS)
    assert r.pct_mse == pytest.approx(0.0, abs=1e-12)  # 40 frames suffice to fit point 0
    assert r.n_points == 100 * 4 - 50  # no frame was dropped whole
    assert r.n_test == 100 and r.dropped_test == 0
    assert np.isfinite(r.predictions[200 - 200 : 250 - 200, 6]).all()


def test_missing_inputs_drop_frames_and_are_counted():
    x, y = _linear_world(300, seed=4)
    x = x.copy()
    x[:10, 2] = np.nan  # agent absent in 10 train frames
    x[250:270, 0] = np.nan  # and in 20 test frames
    r = keypoint_regression(x[:200], y[:200], x[200:], y[200:], (640, 480), PARTS)
    assert r.dropped_train == 10 and r.dropped_test == 20
    assert r.n_train == 190 and r.n_test == 80
    assert r.n_points == 80 * 4
    assert r.pct_mse == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(r.predictions[50:70]).all()
    rows = r.as_rows("keypoints")
    assert ("test", "regression_dropped_frames/keypoints", None, None, 20.0) in rows
    assert any(row[1] == "pct_mse_part/keypoints" and row[2] == "tail" for row in rows)


def test_point_never_seen_in_training_warns_and_is_not_scored():
    x, y = _linear_world(100, seed=5)
    y = y.copy()
    y[:50, 0:2] = np.nan
    with pytest.warns(UserWarning, match="nose"):
        r = keypoint_regression(x[:50], y[:50], x[50:], y[50:], (1, 1), PARTS)
    assert r.n_points == 50 * 3


def test_bad_shapes():
    x, y = _linear_world(20)
    with pytest.raises(ValueError, match="part names"):
        keypoint_regression(x, y, x, y, (1, 1), ["a"])
    with pytest.raises(ValueError, match="size"):
        keypoint_regression(x, y, x, y, np.ones((3, 2)), PARTS)


def test_keypoint_matrix_normalises_and_marks_missing():
    rows = []
    for f in range(3):
        for a in ("m1", "m2"):
            for k in ("nose", "tail"):
                rows.append((f, a, k, 10.0 * f + 1, 20.0 * f + 2, True))
    df = pd.DataFrame(rows, columns=["frame", "agent", "keypoint", "x", "y", "visible"])
    df.loc[(df.frame == 1) & (df.agent == "m2") & (df.keypoint == "tail"), "visible"] = False
    df.loc[(df.frame == 2) & (df.agent == "m1") & (df.keypoint == "nose"), "y"] = np.nan
    df = df[~((df.frame == 0) & (df.agent == "m1") & (df.keypoint == "tail"))]
    m, cols = keypoint_matrix(df, np.array([0, 1, 2, 7]), (100, 200))
    assert cols == [("m1", "nose"), ("m1", "tail"), ("m2", "nose"), ("m2", "tail")]
    assert m.shape == (4, 8)
    assert m[1, 0] == pytest.approx(11 / 100) and m[1, 1] == pytest.approx(22 / 200)
    assert np.isnan(m[0, 2:4]).all()  # no row
    assert np.isnan(m[1, 6:8]).all()  # not visible
    assert np.isnan(m[2, 0:2]).all()  # y missing -> whole point missing
    assert np.isnan(m[3]).all()  # frame without rows
    m2, _ = keypoint_matrix(df, np.array([0]), (100, 200), columns=[("m2", "tail")])
    assert m2.shape == (1, 2)
    with pytest.raises(ValueError, match="several rows for frame 0"):
        keypoint_matrix(pd.concat([df, df.iloc[:1]]), np.arange(3), (1, 1), source="gt.parquet")


def _tracks():
    return pd.DataFrame(
        {
            "frame": [0, 0, 1],
            "agent": [1, 2, 1],
            "cx": [50.0, 10.0, 60.0],
            "cy": [20.0, 40.0, 30.0],
            "angle": [0.0, math.pi / 4, math.pi / 2],
            "major": [40.0, 20.0, 40.0],
            "minor": [10.0, 5.0, 10.0],
        }
    )


def test_mask_baselines():
    m, names = mask_centroid_inputs(_tracks(), np.array([0, 1]), (100, 50), [1, 2])
    assert names == ["a1_cx", "a1_cy", "a2_cx", "a2_cy"]
    assert m[0].tolist() == pytest.approx([0.5, 0.4, 0.1, 0.8])
    assert m[1, :2].tolist() == pytest.approx([0.6, 0.6]) and np.isnan(m[1, 2:]).all()
    e, names = mask_ellipse_inputs(_tracks(), np.array([0, 1]), (100, 50), [1, 2])
    assert e.shape == (2, 12) and names[2] == "a1_cos2theta"
    assert e[0, :6].tolist() == pytest.approx([0.5, 0.4, 1.0, 0.0, 0.4, 0.1])
    assert e[0, 8:10].tolist() == pytest.approx([0.0, 1.0], abs=1e-12)  # 45 deg -> 2θ = 90
    assert e[1, 2:4].tolist() == pytest.approx([-1.0, 0.0], abs=1e-12)
    # θ and θ + π give the same inputs; degrees are accepted too
    t = _tracks()
    t["angle"] = np.rad2deg(t["angle"]) + 180
    e2, _ = mask_ellipse_inputs(t, np.array([0, 1]), (100, 50), [1, 2], angle_unit="degrees")
    np.testing.assert_allclose(e2, e, atol=1e-12)
    with pytest.raises(ValueError, match="missing columns"):
        mask_ellipse_inputs(_tracks().drop(columns="angle"), np.array([0]), (1, 1), [1])


def _two_squares(n):
    """Label maps 20 x 40: slot 1 fills columns 0-9 (rows 5-14), slot 2 columns 30-39."""
    lab = np.zeros((20, 40), np.uint8)
    lab[5:15, 0:10] = 1
    lab[5:15, 30:40] = 2
    return masks_table("v", list(range(n)), [lab] * n)


def _gt_points(rows):
    return pd.DataFrame(rows, columns=["frame", "agent", "keypoint", "x", "y"])


def test_match_gt_agents_on_masks_votes_by_containment_of_one_keypoint():
    rows = []
    for f in range(10):
        # "a" is the animal of slot 2 and "b" of slot 1, except in frames 8 and 9 (a swap)
        ax, bx = (5.0, 35.0) if f >= 8 else (35.0, 5.0)
        rows += [(f, "a", "thorax", ax, 10.0), (f, "b", "thorax", bx, 10.0)]
        # the heads lie in the other animal's mask: only the thorax must vote
        rows += [(f, "a", "head", bx, 10.0), (f, "b", "head", ax, 10.0)]
    rows[0] = (0, "a", "thorax", 20.0, 10.0)  # on the background: no vote
    rows[4] = (1, "a", "thorax", 41.3, 10.2)  # just outside the image: clipped into slot 2
    rows[8] = (2, "a", "thorax", np.nan, np.nan)  # missing: no vote
    m = match_gt_agents(_gt_points(rows), None, [1, 2], masks=_two_squares(10), keypoint="thorax")
    assert m.slot_of == {"a": 2, "b": 1}
    # votes: a 6 for slot 2 (frames 1, 3-7) + 2 for slot 1; b 8 for slot 1 + 2 for slot 2
    assert m.agreement == pytest.approx((6 + 8) / 18)
    assert m.frames == 10
    # only the frames passed vote: frames 8 and 9 alone follow the swapped order
    late = _gt_points(rows).query("frame >= 8")
    m = match_gt_agents(late, None, [1, 2], masks=_two_squares(10), keypoint="thorax")
    assert m.slot_of == {"a": 1, "b": 2} and m.agreement == 1.0
    # slots are looked up by number, in any order
    m = match_gt_agents(_gt_points(rows), None, [2, 1], masks=_two_squares(10), keypoint="thorax")
    assert m.slot_of == {"a": 2, "b": 1}


def test_match_gt_agents_on_masks_without_any_vote_has_no_agreement():
    rows = [(f, g, "thorax", 20.0, 10.0) for f in range(3) for g in ("a", "b")]
    m = match_gt_agents(_gt_points(rows), None, [1, 2], masks=_two_squares(3), keypoint="thorax")
    assert math.isnan(m.agreement)
    assert sorted(m.slot_of) == ["a", "b"]


def test_match_gt_agents_keypoint_stands_for_the_animal_in_the_centroid_vote():
    tracks = pd.DataFrame({"frame": [0, 0], "agent": [1, 2], "cx": [0.0, 10.0], "cy": [0.0, 0.0]})
    # the mean of a's points (3, 0) is nearest slot 1; its thorax (9, 0) is nearest slot 2
    gt = _gt_points(
        [(0, "a", "thorax", 9.0, 0.0), (0, "a", "head", 0.0, 0.0), (0, "a", "tail", 0.0, 0.0)]
    )
    assert match_gt_agents(gt, tracks, [1, 2]).slot_of == {"a": 1}
    assert match_gt_agents(gt, tracks, [1, 2], keypoint="thorax").slot_of == {"a": 2}


def test_match_gt_agents_refuses_ambiguous_or_unknown_requests():
    gt = _gt_points([(0, "a", "thorax", 5.0, 10.0)])
    tracks = pd.DataFrame({"frame": [0], "agent": [1], "cx": [5.0], "cy": [10.0]})
    with pytest.raises(ValueError, match="either the tracks or the masks"):
        match_gt_agents(gt, tracks, [1, 2], masks=_two_squares(1))
    with pytest.raises(ValueError, match="either the tracks or the masks"):
        match_gt_agents(gt, None, [1, 2])
    with pytest.raises(ValueError, match="no keypoint 'abdomen'"):
        match_gt_agents(gt, tracks, [1, 2], keypoint="abdomen", source="gt.parquet")
