"""The gradient-boosted classifier on windowed features (classifiers/gbm.py)."""

import numpy as np
import pytest
import torch

from classifiers.balance import class_weights
from classifiers.gbm import (
    CHUNK,
    GBMClassifier,
    GBMParams,
    quantise,
    train_gbm,
    window_features,
)
from evaluation.metrics import average_precision, mean_average_precision
from tests.classifiers.test_conv1d import BEHAVIOURS, _data

SMALL = GBMParams(windows=(3, 8), max_iter=30, max_leaf_nodes=15, train_stride=1)


def test_window_features_by_hand():
    x = np.array([[1.0], [2.0], [np.nan], [4.0], [5.0]], np.float32)
    f = window_features(x, (1,))
    assert f.shape == (5, 4)  # itself, mean, std, change
    np.testing.assert_allclose(f[:, 1], [1.5, 1.5, 3.0, 4.5, 4.5])  # NaN skipped, ends cut
    np.testing.assert_allclose(f[1, 2], 0.5)
    # change at t=3: mean(4, 5) - mean(nan, 4) = 4.5 - 4
    np.testing.assert_allclose(f[3, 3], 0.5)
    assert np.isnan(f[2, 0])
    assert np.isnan(window_features(np.full((4, 1), np.nan, np.float32), (1,))[:, 1]).all()


def test_window_features_of_some_rows_equal_the_rows_of_all():
    x = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(
        window_features(x, (2, 5), slice(10, 20)), window_features(x, (2, 5))[10:20], rtol=1e-6
    )


def test_class_weights_balance_the_frames():
    y = np.array([0] * 90 + [1] * 10)
    w = class_weights(y, 3)
    assert w[2] == 0  # unseen
    assert w[0] * 90 == pytest.approx(w[1] * 10) == pytest.approx(50)


def test_learns_a_temporal_pattern_and_shuffled_labels_stay_at_chance():
    train, (x_test, y_test) = _data()
    clf = train_gbm([x for x, _ in train], [y for _, y in train], 3, SMALL, seed=0)
    probs = clf.predict_proba([x_test])[0]
    assert probs.shape == (len(x_test), 3)
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-5)
    learned = mean_average_precision(average_precision(y_test, probs, BEHAVIOURS))
    rng = np.random.default_rng(1)
    shuffled = train_gbm(
        [x for x, _ in train], [rng.permutation(y) for _, y in train], 3, SMALL, seed=0
    )
    chance = mean_average_precision(
        average_precision(y_test, shuffled.predict_proba([x_test])[0], BEHAVIOURS)
    )
    assert learned > 0.8 and chance < 0.5, (learned, chance)


def test_the_exported_trees_predict_as_scikit_learn_does(monkeypatch):
    from sklearn.ensemble import HistGradientBoostingClassifier

    fitted = []
    original = HistGradientBoostingClassifier.fit

    def keep(self, *args, **kwargs):
        fitted.append((self, args[0]))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(HistGradientBoostingClassifier, "fit", keep)
    train, _ = _data()
    x = train[0][0].copy()
    x[::7, 1] = np.nan  # missing values take the learned side
    for labels in (train[0][1], np.where(train[0][1] == 0, 0, 2)):  # 3 and 2 behaviours seen
        clf = train_gbm([x], [labels], 3, SMALL)
        model, inputs = fitted[-1]
        ours = clf._proba(inputs)[:, clf.classes]
        np.testing.assert_allclose(ours, model.predict_proba(inputs), atol=1e-6)


def test_state_round_trip_loads_weights_only_and_predicts_the_same(tmp_path):
    train, (x_test, _) = _data()
    clf = train_gbm([x for x, _ in train], [y for _, y in train], 3, SMALL)
    torch.save(clf.state(), tmp_path / "m.pt")
    loaded = GBMClassifier.from_state(torch.load(tmp_path / "m.pt", weights_only=True))
    np.testing.assert_array_equal(loaded.predict_proba([x_test])[0], clf.predict_proba([x_test])[0])


def test_chunked_prediction_equals_one_pass(monkeypatch):
    import classifiers.gbm as gbm

    train, (x_test, _) = _data()
    clf = train_gbm([x for x, _ in train], [y for _, y in train], 3, SMALL)
    whole = clf.predict_proba([x_test])[0]
    assert len(x_test) < CHUNK
    monkeypatch.setattr(gbm, "CHUNK", 97)  # chunk borders inside windows
    np.testing.assert_allclose(clf.predict_proba([x_test])[0], whole, atol=1e-6)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="windows"):
        GBMParams(windows=(0,))
    with pytest.raises(ValueError, match="class_weight"):
        GBMParams(class_weight="auto")
    x = np.zeros((10, 2), np.float32)
    with pytest.raises(ValueError, match="at least two behaviours"):
        train_gbm([x], [np.zeros(10, np.int64)], 3, SMALL)
    with pytest.raises(ValueError, match="class indices"):
        train_gbm([x], [np.full(10, 5)], 3, SMALL)


def _whole_video(clf: GBMClassifier, x: np.ndarray, chunk: int, described: list) -> np.ndarray:
    """A whole video predicted in blocks of ``chunk`` frames sliced out of it.

    What ``predict_proba`` did before prediction streamed: the reference for the chunks. The
    windowed features of each block are appended to ``described``.
    """
    n, m = len(x), clf.params.margin
    parts = []
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        lo, hi = max(0, s - m), min(n, e + m)
        described.append(window_features(x[lo:hi], clf.params.windows, slice(s - lo, e - lo)))
        parts.append(clf._proba(quantise(described[-1], clf.edges)))
    return np.concatenate(parts)


@pytest.mark.parametrize("chunk", [7, 50])
def test_prediction_from_chunks_equals_the_whole_video_to_the_bit(monkeypatch, chunk):
    import classifiers.gbm as gbm

    train, (x_test, _) = _data()
    offset = np.float32([0, 1e4, 0])  # a large value: sums started elsewhere round otherwise
    clf = train_gbm([x + offset for x, _ in train], [y for _, y in train], 3, SMALL)
    assert clf.context_frames == 8 == max(SMALL.windows)
    x = x_test[:700] + offset
    w = SMALL.windows  # the same frames' windowed features, the sums started 50 rows later:
    assert (
        window_features(x, w, slice(100, 700)) != window_features(x[50:], w, slice(50, 650))
    ).any()
    x[300:310] = np.nan  # a gap in the frames, as classifiers.features.contiguous fills it
    pieces = np.split(x, np.arange(chunk, len(x), chunk))
    described = []  # the windowed features predict_stream computes, block by block

    def recorded(*args):
        described.append(window_features(*args))
        return described[-1]

    monkeypatch.setattr(gbm, "window_features", recorded)
    for block in (CHUNK, 97):  # blocks larger and smaller than the video
        monkeypatch.setattr(gbm, "CHUNK", block)
        expected = []
        whole = _whole_video(clf, x, block, expected)
        described.clear()
        streamed = np.concatenate(list(clf.predict_stream(iter(pieces))))
        np.testing.assert_array_equal(streamed, whole)  # first and last frames too
        assert len(described) == len(expected)
        for got, want in zip(described, expected, strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(clf.predict_proba([x])[0], whole)
    # The context matters: chunks predicted on their own differ at their borders.
    alone = np.concatenate([clf.predict_proba([p])[0] for p in pieces])
    assert np.abs(alone - whole).max() > 1e-3
    with pytest.raises(ValueError, match=r"features must be \(n, 3\)"):
        list(clf.predict_stream(iter([x[:10], x[:10, :2]])))
