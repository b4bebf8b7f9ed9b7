"""Bouts from known toy sequences (evaluation/bouts.py)."""

import numpy as np
import pytest

from evaluation.bouts import bout_scores, bouts_frame, drop_short_bouts, runs, smooth

B = ["attack", "mount", "other"]
A, M, BG = 0, 1, 2


def seq(*parts):
    return np.concatenate([np.full(n, c) for c, n in parts])


def test_runs():
    v, a, b = runs(np.array([2, 2, 0, 0, 0, 2, 1]))
    assert v.tolist() == [2, 0, 2, 1] and a.tolist() == [0, 2, 5, 6] and b.tolist() == [2, 5, 6, 7]
    assert [len(x) for x in runs(np.array([], int))] == [0, 0, 0]


def test_bout_scores_of_a_known_sequence():
    truth = seq((BG, 10), (A, 10), (BG, 10), (A, 4), (BG, 10), (M, 6), (BG, 10))
    # attack bout 1 half covered (found), attack bout 2 missed, one false attack in the
    # background; mount predicted over 4 of its 6 frames (found) plus 6 frames after it, so
    # the predicted mount bout (10 frames) lies 4/10 on true mount: false.
    pred = seq((BG, 15), (A, 5), (BG, 6), (A, 3), (BG, 15), (M, 10), (BG, 6))
    pred[-6:] = BG
    assert len(truth) == len(pred) == 60
    scores = bout_scores([(truth, pred)], B).set_index("behaviour")
    assert scores.loc["attack"].tolist() == pytest.approx([2, 1, 1, 2, 1, 0.5, 0.5, 0.5])
    # attack's second predicted bout (frames 26-28) lies on background: false.
    mount = scores.loc["mount"]
    assert [mount.true_bouts, mount.found, mount.predicted_bouts, mount["false"]] == [1, 1, 1, 0]


def test_bout_scores_sum_over_videos_and_say_nan_without_bouts():
    truth = seq((BG, 5), (A, 5), (BG, 5))
    s = bout_scores([(truth, truth), (truth, np.full(15, BG))], B).set_index("behaviour")
    assert s.loc["attack", "true_bouts"] == 2 and s.loc["attack", "found"] == 1
    assert s.loc["attack", "precision"] == 1.0 and s.loc["attack", "recall"] == 0.5
    assert np.isnan(s.loc["mount", "F1"])  # no true and no predicted mount bout
    assert "other" not in s.index
    wrong = bout_scores([(truth, np.roll(truth, 5))], B).set_index("behaviour")
    assert wrong.loc["attack", "F1"] == 0.0


def test_bouts_table_uses_file_frames_and_mean_probability():
    pred = seq((BG, 3), (M, 4), (BG, 3))
    probs = np.full((10, 3), 0.1)
    probs[3:7, M] = [0.5, 0.6, 0.7, 0.8]
    df = bouts_frame("v", np.arange(100, 110), pred, probs, B)
    assert df.to_dict("records") == [
        {
            "video_id": "v",
            "behaviour": "mount",
            "start": 103,
            "stop": 107,
            "mean_probability": pytest.approx(0.65),
        }
    ]


def test_smooth_and_drop_short_bouts():
    p = np.zeros((9, 2))
    p[:, 1] = 1
    p[4] = [1, 0]  # a one-frame flicker
    s = smooth(p, 3)
    np.testing.assert_allclose(s.sum(1), 1)
    assert (s.argmax(1) == 1).all()
    np.testing.assert_array_equal(smooth(p, 1), p)
    flicker = seq((BG, 10), (A, 2), (BG, 10), (A, 8), (M, 1), (A, 5))
    out = drop_short_bouts(flicker, 3)
    np.testing.assert_array_equal(out, seq((BG, 22), (A, 14)))
    np.testing.assert_array_equal(drop_short_bouts(seq((A, 2), (BG, 5)), 3), seq((BG, 7)))
