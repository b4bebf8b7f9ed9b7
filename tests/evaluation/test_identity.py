"""Identity metrics: mask IoU, IDF1, ID switches and keypoint consistency."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evaluation.identity import (
    frame_iou,
    keypoint_consistency,
    keypoints_gt_points,
    mask_metrics,
)


def _world(n=20):
    """Two 4x4 squares; returns ground-truth label maps."""
    maps = np.zeros((n, 20, 30), np.uint8)
    for t in range(n):
        maps[t, 2:6, 2 + t % 5 : 6 + t % 5] = 1
        maps[t, 12:16, 20:24] = 2
    return maps


def test_perfect_and_permuted():
    gt = _world()
    pred = np.where(gt == 1, 2, np.where(gt == 2, 1, 0)).astype(np.uint8)
    m = mask_metrics(list(enumerate(pred)), list(enumerate(gt)), 2)
    assert m.mapping == {1: 2, 2: 1}
    assert m.iou == {1: 1.0, 2: 1.0} and m.idf1 == 1.0 and m.id_switches == 0


def test_swap_half_way_costs_idf1_and_one_switch_each():
    gt = _world()
    pred = gt.copy()
    pred[10:] = np.where(gt[10:] == 1, 2, np.where(gt[10:] == 2, 1, 0))
    m = mask_metrics(list(enumerate(pred)), list(enumerate(gt)), 2)
    assert m.idf1 == pytest.approx(0.5)
    assert m.id_switches == 2
    assert m.iou[1] == pytest.approx(0.5) and m.iou[2] == pytest.approx(0.5)


def test_missing_agent_and_partial_iou():
    gt = _world(10)
    pred = gt.copy()
    pred[pred == 2] = 0  # agent 2 never found
    pred[:, 2:6, :] = np.where(gt[:, 2:6, :] == 1, 1, 0)
    pred[:, 2:4] = 0  # half of agent 1
    m = mask_metrics(list(enumerate(pred)), list(enumerate(gt)), 2)
    assert m.iou[1] == pytest.approx(0.5)
    assert m.iou[2] == 0.0
    # agent 1's IoU 0.5 still counts as a match at threshold 0.5; agent 2 is all misses
    assert m.idtp == 10 and m.idfn == 10 and m.idfp == 0


def test_frame_iou_and_errors():
    a = np.array([[1, 1, 0], [0, 2, 2]])
    b = np.array([[1, 0, 0], [0, 2, 2]])
    iou = frame_iou(a, b, 2, 2)
    assert iou[0, 0] == pytest.approx(0.5) and iou[1, 1] == 1.0 and iou[0, 1] == 0
    with pytest.raises(ValueError, match="differ in size"):
        frame_iou(a, b[:, :2], 2, 2)
    gt = _world(5)
    with pytest.raises(ValueError, match="ends before frame 4"):
        mask_metrics(list(enumerate(gt[:4])), list(enumerate(gt)), 2)
    with pytest.raises(ValueError, match="frames differ"):
        mask_metrics([(1, gt[0])], [(0, gt[0])], 2)


def test_keypoint_consistency():
    gt = _world(10)
    rows = []
    for t in range(10):
        rows.append((t, "a", 3.5 + t % 5, 3.5))  # inside square 1
        rows.append((t, "b", 21.5, 13.5))  # inside square 2
    pts = pd.DataFrame(rows, columns=["frame", "track", "x", "y"])
    pred = gt.copy()
    pred[7:] = np.where(gt[7:] == 1, 2, np.where(gt[7:] == 2, 1, 0))  # swap at frame 7
    k = keypoint_consistency(list(enumerate(pred)), pts, 2)
    assert k.mapping == {"a": 1, "b": 2}
    assert k.consistency == pytest.approx(0.7) and k.covered == 1.0 and k.points == 20
    pts.loc[0, "x"] = np.nan
    pts.loc[1, "x"] = 29.0  # background
    k = keypoint_consistency(list(enumerate(gt)), pts, 2)
    assert k.points == 19 and k.covered == pytest.approx(18 / 19)


def test_keypoints_gt_points():
    kp = pd.DataFrame(
        {
            "video_id": "v",
            "frame": [0, 0, 0, 0],
            "agent": [1, 1, 2, 2],
            "keypoint": ["thorax", "head", "thorax", "head"],
            "x": [1.0, 3.0, 5.0, 7.0],
            "y": [0.0, 2.0, 4.0, 6.0],
        }
    )
    pts = keypoints_gt_points(kp, "thorax")
    assert pts[["track", "x"]].values.tolist() == [[1, 1.0], [2, 5.0]]
    assert keypoints_gt_points(kp).x.tolist() == [2.0, 6.0]
    with pytest.raises(ValueError, match="no keypoint 'tail'"):
        keypoints_gt_points(kp, "tail")
