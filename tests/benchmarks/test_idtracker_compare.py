"""``benchmarks/idtracker_compare.py``: the point-based identity measure on toy tracks.

Only the scoring function: the benchmark itself needs idtracker.ai and the shared videos.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.benchmarks.test_ablations import load_runner
from tests.benchmarks.test_runners import ROOT


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # for `from machine import ...`
    return load_runner("idtracker_compare")


def truth(n: int = 10) -> np.ndarray:
    """Two animals walking side by side, 100 px apart."""
    t = np.zeros((n, 2, 2))
    t[:, 0] = np.c_[np.arange(n) * 5.0, np.full(n, 50.0)]
    t[:, 1] = np.c_[np.arange(n) * 5.0, np.full(n, 150.0)]
    return t


def test_a_swap_after_frame_7_of_10_gives_0_7_and_two_switches(bench):
    gt = truth()
    pred = gt[:, ::-1] + 3.0  # identities in the other order, a little off
    pred[7:] = pred[7:, ::-1]  # swapped for the last 3 frames
    r = bench.point_identity(pred, gt, gate=20.0)
    assert r.consistency == pytest.approx(0.7)
    assert r.mapping == {0: 1, 1: 0}
    assert r.switches == 2  # each animal changes identity once
    assert r.matched == 1.0 and r.all_given == 1.0 and r.labelled == 20


def test_missing_points_unlabelled_frames_and_the_gate(bench):
    gt = truth()
    pred = gt.copy()
    pred[2, 1] = np.nan  # the tracker gives no position for identity 1 in frame 2
    pred[5, 0] += 30.0  # too far from animal 0 in frame 5 (gate 20)
    gt[9] = np.nan  # frame 9 unlabelled
    r = bench.point_identity(pred, gt, gate=20.0)
    assert r.labelled == 18
    assert r.consistency == pytest.approx(16 / 18)
    assert r.matched == pytest.approx(16 / 18)
    assert r.all_given == pytest.approx(0.9)
    assert r.switches == 0


def test_the_frame_matching_takes_the_most_pairs_within_the_gate(bench):
    # Least total distance alone would pair animal 0 with point 0 (0 px) and leave animal 1
    # 56.6 px from point 1, past the gate (45): one match. Two matches within the gate exist
    # (40 px each), as CLEAR-MOT style matching takes them.
    gt = np.array([[[0.0, 0.0], [40.0, 0.0]]])
    pred = np.array([[[0.0, 0.0], [0.0, 40.0]]])
    r = bench.point_identity(pred, gt, gate=45.0)
    assert r.matched == 1.0
    assert r.mapping == {0: 1, 1: 0}


def test_frames_of_pads_a_short_trajectory_with_nan(bench):
    t = np.ones((3, 2, 2))
    assert bench.frames_of(t, 2).shape == (2, 2, 2)
    out = bench.frames_of(t, 5)
    assert out.shape == (5, 2, 2) and np.isnan(out[3:]).all() and (out[:3] == 1).all()


def test_the_params_toml_parses_and_names_the_interval(bench, tmp_path):
    import tomllib

    p = tomllib.loads(bench.idtracker_params(tmp_path / "v.mp4", 300, tmp_path, "case"))
    assert p["tracking_intervals"] == [[0, 300]] and p["number_of_animals"] == 2
    assert p["video_paths"] == [str(tmp_path / "v.mp4")]
