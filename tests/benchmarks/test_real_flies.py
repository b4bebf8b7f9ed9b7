"""``benchmarks/real_flies.py``: the ground truth it scores against is ordered by mask slot.

The benchmark itself trains for many minutes on the shared fly videos; this checks its glue
between the keypoints_gt table, the masks and the evaluation functions on a toy clip.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from pipeline.masks import masks_table

ROOT = Path(__file__).resolve().parents[2]
NODES = ["head", "thorax"]


def load_real_flies(monkeypatch):
    """The script imported by path, with ``benchmarks/`` on ``sys.path`` as when it is run."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(
        "bench_real_flies", ROOT / "benchmarks" / "real_flies.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gt_by_slot_orders_the_flies_by_the_mask_holding_their_thorax(monkeypatch, tmp_path):
    real_flies = load_real_flies(monkeypatch)
    n = 6
    lab = np.zeros((20, 40), np.uint8)
    lab[:, :20] = 1
    lab[:, 20:] = 2
    masks = tmp_path / "clip.masks.parquet"
    pq.write_table(masks_table("clip", list(range(n)), [lab] * n), masks)
    rows = []
    for f in range(n):
        # fly "0" lives in slot 2, fly "1" in slot 1, except in the first two frames (not
        # scored: first = 2), where they are the other way round
        x0, x1 = (5.0, 35.0) if f < 2 else (35.0, 5.0)
        rows += [(f, "0", "thorax", x0, 10.0), (f, "1", "thorax", x1, 10.0)]
        rows += [(f, "0", "head", x0 + 1, 11.0), (f, "1", "head", x1 + 1, 11.0)]
    gt = pd.DataFrame(rows, columns=["frame", "agent", "keypoint", "x", "y"])
    arr, agreement = real_flies.gt_by_slot(gt, masks, n, NODES, 2, "clip.keypoints.parquet")
    assert agreement == 1.0
    assert arr.shape == (n, 2, 2, 2)
    # slot 1 (index 0) holds fly "1" in every frame, unscored ones included
    assert arr[:, 0, 1, 0].tolist() == [35.0, 35.0, 5.0, 5.0, 5.0, 5.0]
    assert arr[3, 1].tolist() == [[36.0, 11.0], [35.0, 10.0]]
    _, agreement = real_flies.gt_by_slot(gt, masks, n, NODES, 0, "clip.keypoints.parquet")
    assert agreement == 8 / 12
