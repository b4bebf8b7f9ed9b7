"""The evaluate stage's streamed passes equal the whole-video computation (issue 21).

Each streamed pass is run with a window of 7 frames (hundreds of windows, frames split at
every possible place) against one window over everything, and the library functions it
replaced are compared with their chunked counterparts. Counts and assignments must be equal;
float sums added chunk by chunk may differ in their last digit only.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import torch

from evaluation.chunks import FrameOrder, FrameStream, windows
from evaluation.identity import id_switches, mask_metrics
from evaluation.regression import KeypointRegression, keypoint_regression
from pipeline.config import stage_config
from pipeline.stage import StageContext
from tests.stages.test_classify import load_project, run_stages
from tests.stages.test_evaluate import STAGES, project


def _table(frames, rng):
    return pa.table(
        {
            "frame": pa.array(frames, pa.int32()),
            "value": pa.array(rng.normal(size=len(frames))),
        }
    )


@pytest.mark.parametrize("ordered", [True, False])
def test_windows_hold_every_row_once_with_all_rows_of_their_frames(ordered):
    rng = np.random.default_rng(0)
    # gaps, repeated frames, a stream that starts late and one that ends early
    a = np.repeat(np.r_[0:30, 45:80], 3)
    b = np.r_[12:100]
    ta, tb = _table(a, rng), _table(b, rng)
    if not ordered:
        ta = ta.take(rng.permutation(len(a)))
    order = FrameOrder()
    for batch in ta.to_batches(max_chunksize=10):
        order.add(batch.column("frame").to_numpy())
    assert order.ordered == ordered
    streams = [
        FrameStream(
            lambda t=t: [pa.Table.from_batches([x]) for x in t.to_batches(max_chunksize=10)],
            t.schema,
            o,
        )
        for t, o in ((ta, order.ordered), (tb, True))
    ]
    seen = {0: [], 1: []}
    for chunk in windows(streams, 7):
        frames = [set(c["frame"]) for c in chunk]
        lo = min(min(f) for f in frames if f)
        assert all(f <= set(range(lo, lo + 7)) for f in frames)
        for i, c in enumerate(chunk):
            seen[i].append(c)
    got_a = pd.concat(seen[0], ignore_index=True)
    want_a = ta.to_pandas().sort_values("frame", kind="stable").reset_index(drop=True)
    pd.testing.assert_frame_equal(got_a, want_a)
    pd.testing.assert_frame_equal(pd.concat(seen[1], ignore_index=True), tb.to_pandas())


def test_regression_scored_in_chunks_of_7_frames_equals_the_whole_score():
    rng = np.random.default_rng(3)
    parts = ["nose", "tail", "nose", "tail"]
    x = rng.uniform(size=(700, 6))
    y = x @ rng.normal(size=(6, 8)) + rng.normal(scale=0.01, size=(700, 8))
    x[rng.uniform(size=700) < 0.05, 2] = np.nan  # frames dropped for a missing input
    y[rng.uniform(size=(700, 8)) < 0.1] = np.nan  # holes in the ground truth
    y[300:350, 6:8] = np.nan  # a point missing from the first test frames altogether
    size = np.tile([[640.0, 480.0]], (400, 1))
    size[200:] = [320.0, 240.0]
    whole = keypoint_regression(x[:300], y[:300], x[300:], y[300:], size, parts)
    reg = KeypointRegression(x[:300], y[:300], parts)
    pred = np.concatenate(
        [
            reg.score(x[300 + i : 307 + i], y[300 + i : 307 + i], size[i : i + 7])
            for i in range(0, 400, 7)
        ]
    )
    chunked = reg.result()
    for f in ("n_points", "n_train", "n_test", "dropped_train", "dropped_test"):
        assert getattr(chunked, f) == getattr(whole, f)
    assert chunked.pct_mse == pytest.approx(whole.pct_mse, rel=1e-12)
    assert chunked.pixel_error == pytest.approx(whole.pixel_error, rel=1e-12)
    pd.testing.assert_frame_equal(chunked.per_part, whole.per_part, rtol=1e-12)
    np.testing.assert_allclose(pred, whole.predictions, rtol=1e-12)
    # one chunk: bit for bit
    one = KeypointRegression(x[:300], y[:300], parts)
    one.score(x[300:], y[300:], size)
    assert one.result().as_rows("a") == whole.as_rows("a")


def test_mask_metrics_keep_the_per_frame_results_of_the_whole_video():
    rng = np.random.default_rng(1)
    gt, pred = [], []
    for f in range(60):
        g = np.zeros((12, 12), np.uint8)
        g[1:5, 1:5], g[6:11, 6:11] = 1, 2
        p = np.roll(g, rng.integers(-2, 3), axis=1)
        if 20 <= f < 30:
            p = np.where(p > 0, 3 - p, 0)  # swapped identities
        if f in (40, 41):
            p[:] = 0  # nothing found
        gt.append((f, g))
        pred.append((f, p.astype(np.uint8)))
    m = mask_metrics(pred, gt, 2)
    assert m.per_frame_iou.shape == (60, 2, 2)
    assert m.id_switches == id_switches(m.per_frame_iou, 0.5) > 0
    assert m.frames == 60 and m.present == {1: 60, 2: 60}
    assert (
        m.idfp
        == int(sum((np.bincount(p.ravel(), minlength=3)[1:] > 0).sum() for _, p in pred)) - m.idtp
    )


def test_stage_regression_in_windows_of_7_frames_equals_one_window(tmp_path, monkeypatch):
    import stages.evaluate as ev

    torch.set_num_threads(1)
    path = project(tmp_path)
    # one ground truth out of frame order: that video is sorted (stably) before the windows
    gt = tmp_path / "gt" / "v0.parquet"
    df = pd.read_parquet(gt)
    df.sample(frac=1, random_state=0).to_parquet(gt)
    run_stages(path, STAGES)
    proj = load_project(path, stages=STAGES)
    stages = {s.name: s for s in STAGES}
    ctx = StageContext(
        proj, ev.STAGE, stage_config(proj, ev.STAGE), stages, None, list(proj.videos)
    )
    notes_whole, notes_7 = [], []
    whole = ev._regression(ctx, notes_whole, chunk=10**6)
    chunked = ev._regression(ctx, notes_7, chunk=7)
    assert notes_7 == notes_whole and len(whole) == len(chunked) > 0
    for a, b in zip(whole, chunked, strict=True):
        assert a[:4] == b[:4]
        assert b[4] == pytest.approx(a[4], rel=1e-12, nan_ok=True)
    assert ev._complete_frames(ctx, proj.videos[2]).dtype == np.int32
