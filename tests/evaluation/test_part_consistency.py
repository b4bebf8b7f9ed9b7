"""Body-part consistency of discovered keypoints on hand-built flies."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from evaluation.part_consistency import part_consistency, point_array

NODES = ["head", "thorax", "tail"]
N = 4


def _flies():
    """(N, 2, 3, 2) GT: two flies, thorax at the origin of a body frame that turns 90°/frame.

    Body coordinates: head (10, 0), thorax (0, 0), tail (-10, 0). Fly 1 sits at (50, 50),
    fly 2 at (150, 50).
    """
    gt = np.zeros((N, 2, 3, 2))
    for t in range(N):
        for a, centre in enumerate([(50.0, 50.0), (150.0, 50.0)]):
            gt[t, a] = [_to_image(centre, t, body) for body in [(10, 0), (0, 0), (-10, 0)]]
    return gt


def _to_image(centre, t, body):
    ang = t * math.pi / 2
    u, v = body
    return (
        centre[0] + math.cos(ang) * u - math.sin(ang) * v,
        centre[1] + math.sin(ang) * u + math.cos(ang) * v,
    )


def _row(table, agent, keypoint):
    row = table[(table.agent == agent) & (table.keypoint == keypoint)]
    assert len(row) == 1, table
    return row.iloc[0]


def test_modal_node_share_and_body_frame_spread():
    gt = _flies()
    kp = np.full((N, 2, 3, 2), np.nan)
    for t in range(N):
        # keypoint 0: always 1 px beside fly 1's head, fixed on the body
        kp[t, 0, 0] = _to_image((50, 50), t, (10, 1))
        # keypoint 1: on the head in frames 0-1, on the tail in frames 2-3
        kp[t, 0, 1] = _to_image((50, 50), t, (10, 0) if t < 2 else (-10, 0))
        # keypoint 2: fixed in the image at (60, 50) while the fly turns under it
        kp[t, 0, 2] = (60.0, 50.0)
        # agent 2's keypoint 0 sits on its own thorax
        kp[t, 1, 0] = gt[t, 1, 1]
    c = part_consistency(kp, gt, NODES)
    assert list(c.columns) == ["agent", "keypoint", "node", "share", "median_px", "spread_px"]
    k0 = _row(c, 1, 0)
    assert (k0.node, k0.share) == ("head", 1.0)
    assert k0.median_px == pytest.approx(1.0)
    assert k0.spread_px == pytest.approx(0.0, abs=1e-12)
    k1 = _row(c, 1, 1)
    # half on the head, half on the tail: a tie goes to the lower node index
    assert (k1.node, k1.share) == ("head", 0.5)
    assert k1.median_px == pytest.approx(0.0, abs=1e-12)
    # body coordinates (10, 0) twice and (-10, 0) twice: variance 100 along the body axis
    assert k1.spread_px == pytest.approx(10.0)
    k2 = _row(c, 1, 2)
    # the fly turns under it: body coordinates (10, 0), (0, -10), (-10, 0), (0, 10), so
    # nearest to the head, the thorax, the tail, the thorax
    assert (k2.node, k2.share) == ("thorax", 0.5)
    assert k2.median_px == pytest.approx(5.0)
    assert k2.spread_px == pytest.approx(10.0)
    a2 = _row(c, 2, 0)
    assert (a2.node, a2.share, a2.median_px) == ("thorax", 1.0, 0.0)
    # agent 2's keypoints 1 and 2 are never found: no rows
    assert len(c[c.agent == 2]) == 1


def test_missing_ground_truth_frames_are_left_out():
    gt = _flies()
    gt[3, 0] = np.nan  # fly 1 not annotated in frame 3
    gt[1, 0, 0] = np.nan  # nor its head in frame 1
    kp = np.full((N, 2, 1, 2), np.nan)
    for t in range(N):
        kp[t, 0, 0] = _to_image((50, 50), t, (10, 0) if t != 2 else (-10, 0))
    c = part_consistency(kp, gt, NODES)
    k = _row(c, 1, 0)
    # frame 3 has no candidate node; in frame 1 the nearest node left is the thorax (10 px)
    assert (k.node, k.share) == ("head", pytest.approx(1 / 3))
    assert k.median_px == pytest.approx(0.0, abs=1e-12)  # 0, 10, 0
    # frame 1 has no body frame (no head): spread over frames 0 and 2 only, (10,0) and (-10,0)
    assert k.spread_px == pytest.approx(10.0)


def test_absent_ground_truth_agent_gives_no_row():
    gt = _flies()
    gt[:, 1] = np.nan
    kp = np.zeros((N, 2, 1, 2))  # both agents' keypoints present everywhere
    c = part_consistency(kp, gt, NODES)
    assert c.agent.tolist() == [1]


def test_whole_frame_keypoints_take_the_nearest_node_of_any_fly():
    gt = _flies()
    kp = np.full((N, 1, 2, 2), np.nan)
    for t in range(N):
        kp[t, 0, 0] = _to_image((150, 50), t, (-10, 2))  # beside fly 2's tail
        kp[t, 0, 1] = gt[t, t % 2, 0]  # fly 1's head, then fly 2's head
    c = part_consistency(kp, gt, NODES)
    assert c.agent.tolist() == [0, 0]
    k0, k1 = _row(c, 0, 0), _row(c, 0, 1)
    assert (k0.node, k0.share, k0.median_px) == ("tail", 1.0, pytest.approx(2.0))
    # fly 2's body frame: the keypoint is fixed on it
    assert k0.spread_px == pytest.approx(0.0, abs=1e-12)
    # on whichever fly's head: the same body part, the same body coordinates
    assert (k1.node, k1.share) == ("head", 1.0)
    assert k1.spread_px == pytest.approx(0.0, abs=1e-12)


def test_shapes_and_nodes_are_checked():
    gt = _flies()
    with pytest.raises(ValueError, match="3 keypoint agents for 2 ground-truth agents"):
        part_consistency(np.zeros((N, 3, 1, 2)), gt, NODES)
    with pytest.raises(ValueError, match="do not fit"):
        part_consistency(np.zeros((N + 1, 2, 1, 2)), gt, NODES)
    with pytest.raises(ValueError, match="do not fit"):
        part_consistency(np.zeros((N, 2, 1, 2)), gt, NODES[:2])
    with pytest.raises(ValueError, match="neck"):
        part_consistency(np.zeros((N, 2, 1, 2)), gt, NODES, origin="neck")


def test_point_array_places_rows_and_ignores_others():
    table = pd.DataFrame(
        {
            "frame": [0, 0, 2, 1, 1],
            "agent": [1, 2, 2, 3, 1],
            "keypoint": ["head", "tail", "head", "head", "wing"],
            "x": np.array([1.5, 2.0, 3.0, 9.0, 9.0], np.float32),
            "y": np.array([4.0, 5.0, 6.0, 9.0, 9.0], np.float32),
        }
    )
    arr = point_array(table, 3, [2, 1], ["head", "tail"])
    assert arr.shape == (3, 2, 2, 2) and arr.dtype == np.float64
    assert arr[0, 1, 0].tolist() == [1.5, 4.0]  # agent 1 is the second agent
    assert arr[0, 0, 1].tolist() == [2.0, 5.0]
    assert arr[2, 0, 0].tolist() == [3.0, 6.0]
    # agent 3 and the wing are not asked for; every other cell is missing
    assert np.isfinite(arr).all(-1).sum() == 3
