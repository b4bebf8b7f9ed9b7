"""The validation share (classifiers/validation.py) and early stopping on it."""

import numpy as np
import pytest
import torch

from classifiers.conv1d import Conv1DParams, train_conv1d
from classifiers.gbm import GBMParams, train_gbm
from classifiers.validation import choose_thresholds, decide, split_validation
from evaluation.bouts import runs
from tests.classifiers.test_conv1d import _data


def test_the_validation_share_never_shares_a_bout_or_a_window_with_training():
    train, _ = _data()
    targets = [y for _, y in train]
    guard = 16
    for seed in range(5):
        fit, val = split_validation(targets, 0.2, guard, seed)
        held = sum((v >= 0).sum() for v in val) / sum((y >= 0).sum() for y in targets)
        assert 0.1 < held < 0.4, held
        for y, f, v in zip(targets, fit, val, strict=True):
            assert not ((f >= 0) & (v >= 0)).any()
            np.testing.assert_array_equal(v[v >= 0], y[v >= 0])  # labels kept as they are
            np.testing.assert_array_equal(f[f >= 0], y[f >= 0])
            _, starts, stops = runs(y)
            for a, b in zip(starts, stops, strict=True):  # every bout on one side only
                assert not ((f[a:b] >= 0).any() and (v[a:b] >= 0).any()), (seed, a, b)
            near = np.convolve(v >= 0, np.ones(2 * guard + 1), mode="same") > 0
            assert not (near & (f >= 0)).any()  # no train frame within a window of validation


def test_the_validation_share_refuses_what_it_cannot_split():
    with pytest.raises(ValueError, match="share must be in"):
        split_validation([np.zeros(100, int)], 1.0, 5, 0)
    with pytest.raises(ValueError, match="labelled block"):
        split_validation([np.full(100, -1)], 0.2, 5, 0)
    with pytest.raises(ValueError, match="every train frame of some behaviour"):
        split_validation([np.repeat([0, 1], 50)], 0.2, 100, 0)


def test_the_validation_share_leaves_every_behaviour_train_frames():
    # Mostly "other" (0); behaviour 1 has one bout, behaviour 2 two: 1 is never validated on,
    # and at most one bout of 2 is.
    y = np.zeros(3000, int)
    y[1400:1440], y[300:330], y[2500:2530] = 1, 2, 2
    for seed in range(20):
        fit, val = split_validation([y], 0.3, 10, seed)
        for c in (0, 1, 2):
            assert (fit[0] == c).any(), (seed, c)
        assert not (val[0] == 1).any()
    assert any((split_validation([y], 0.3, 10, s)[1][0] == 2).any() for s in range(20))


def test_thresholds_maximise_f1_and_decide_applies_them():
    y = np.array([0, 0, 1, 1, 1, 2, 2, 2])
    p = np.array(
        [[0.3, 0.0, 0.7], [0.25, 0.0, 0.75], [0, 0.2, 0.8], [0, 0.3, 0.7], [0, 0.1, 0.9]]
        + [[0.1, 0.05, 0.85], [0, 0.0, 1.0], [0.0, 0.01, 0.99]]
    )
    cut, f1 = choose_thresholds(y, p, other=2)
    assert cut[0] == pytest.approx(0.25) and f1[0] == pytest.approx(1.0)
    assert cut[1] == pytest.approx(0.1) and f1[1] == pytest.approx(1.0)
    assert cut[2] == 0.5 and np.isnan(f1[2])
    assert (p.argmax(1) == 2).all()  # argmax finds no behaviour at all
    np.testing.assert_array_equal(decide(p, cut, 2), [0, 0, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(decide(p, None, 2), p.argmax(1))


def test_a_cut_no_better_than_calling_every_frame_keeps_the_default_threshold():
    # Behaviour 0's two validation frames get its lowest probabilities: the best cut takes
    # every frame (F1 0.4, what "all frames are 0" scores), a threshold of 0.0 that would
    # hand behaviour 0 every frame in decide().
    y = np.array([0, 0, 1, 1, 1, 2, 2, 2])
    p = np.array(
        [[0.0, 0.1, 0.9], [0.0, 0.1, 0.9], [0.3, 0.6, 0.1], [0.3, 0.6, 0.1], [0.2, 0.7, 0.1]]
        + [[0.3, 0.1, 0.6], [0.4, 0.0, 0.6], [0.2, 0.0, 0.8]]
    )
    cut, f1 = choose_thresholds(y, p, other=2)
    assert cut[0] == 0.5 and np.isnan(f1[0])
    assert cut[1] == pytest.approx(0.6) and f1[1] == pytest.approx(1.0)
    np.testing.assert_array_equal(decide(p, cut, 2), [2, 2, 1, 1, 1, 2, 2, 2])


def test_early_stopping_stops_and_keeps_the_best_epoch():
    torch.set_num_threads(1)
    train, _ = _data()
    rng = np.random.default_rng(0)
    x = [f for f, _ in train]
    noise = [rng.permutation(y) for _, y in train]  # nothing to learn: validation loss rises
    fit, val = split_validation(noise, 0.3, 8, 0)
    params = Conv1DParams(window=8, stride=1, channels=(16, 16), epochs=30, batch_size=256)
    clf = train_conv1d(x, fit, 3, params, validation=val, patience=2)
    epochs = [h["epoch"] for h in clf.history]
    assert len(epochs) < 30  # stopped early
    best = [h for h in clf.history if h["best"]]
    assert len(best) == 1
    assert best[0]["val_loss"] == min(h["val_loss"] for h in clf.history)
    assert epochs[-1] - best[0]["epoch"] == 2  # patience epochs after the best one
    plain = train_conv1d(x, fit, 3, Conv1DParams(window=8, stride=1, channels=(16, 16), epochs=2))
    assert np.isnan(plain.history[0]["val_loss"]) and plain.history[-1]["best"]


def test_gbm_stops_on_the_validation_share():
    train, _ = _data()
    rng = np.random.default_rng(0)
    x = [f for f, _ in train]
    noise = [rng.permutation(y) for _, y in train]
    fit, val = split_validation(noise, 0.3, 8, 0)
    params = GBMParams(windows=(3, 8), max_iter=200, max_leaf_nodes=15)
    clf = train_gbm(x, fit, 3, params, validation=val, patience=5)
    assert len(clf.trees) < 200 and not np.isnan(clf.history[0]["val_loss"])
