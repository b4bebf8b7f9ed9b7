import numpy as np
import pytest
import torch

from classifiers.conv1d import (
    Conv1DClassifier,
    Conv1DParams,
    FeatureNormaliser,
    WindowedVideos,
    train_conv1d,
)
from evaluation.metrics import average_precision, mean_average_precision

BEHAVIOURS = ["up", "down", "other"]
SMALL = Conv1DParams(
    window=16, stride=1, channels=(16, 16, 16), dropout=0.1, epochs=8, batch_size=64
)


def _toy_video(n, rng):
    """Channel 0 oscillates with period 4 frames during 'up' and 10 frames during 'down'.

    The oscillation's values lie in the range of the background noise, so a frame on its own
    says little: the frequency is visible only in a window of frames.
    """
    x = (0.5 * rng.normal(size=(n, 3))).astype(np.float32)
    y = np.full(n, 2, dtype=np.int64)
    t = int(rng.integers(5, 40))
    while t < n - 30:
        cls, length = int(rng.integers(0, 2)), int(rng.integers(15, 30))
        period = 4 if cls == 0 else 10
        phase = rng.uniform(0, 2 * np.pi)
        x[t : t + length, 0] += 1.5 * np.sin(2 * np.pi * np.arange(length) / period + phase)
        y[t : t + length] = cls
        t += length + int(rng.integers(20, 50))
    return x, y


def _data(seed=0):
    rng = np.random.default_rng(seed)
    train = [_toy_video(1500, rng) for _ in range(2)]
    test = _toy_video(1500, rng)
    return train, test


def test_learns_a_temporal_pattern_and_shuffled_labels_stay_at_chance():
    torch.set_num_threads(1)
    train, (x_test, y_test) = _data()
    clf = train_conv1d([x for x, _ in train], [y for _, y in train], 3, SMALL, seed=0)
    probs = clf.predict_proba([x_test])[0]
    assert probs.shape == (len(x_test), 3)
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-5)
    ap = average_precision(y_test, probs, BEHAVIOURS)
    assert ap["up"] > 0.9 and ap["down"] > 0.9, ap
    assert len(clf.history) == SMALL.epochs and clf.history[-1]["loss"] < clf.history[0]["loss"]

    rng = np.random.default_rng(1)
    shuffled = [rng.permutation(y) for _, y in train]
    control = train_conv1d([x for x, _ in train], shuffled, 3, SMALL, seed=0)
    ap_c = average_precision(y_test, control.predict_proba([x_test])[0], BEHAVIOURS)
    prevalence = np.mean(y_test[:, None] == [0, 1], axis=0)
    # Test labels come in ~30 segments per behaviour, so chance AP scatters around the
    # prevalence by several points; 0.15 is far below the trained model's > 0.9.
    assert mean_average_precision(ap_c) < prevalence.mean() + 0.15, (ap_c, prevalence)


def test_multilabel_option():
    train, (x_test, y_test) = _data(seed=3)
    onehot = [np.eye(3, dtype=np.float32)[y] for _, y in train]
    params = Conv1DParams(**{**SMALL.__dict__, "multilabel": True, "epochs": 6})
    clf = train_conv1d([x for x, _ in train], onehot, 3, params, seed=1)
    probs = clf.predict_proba([x_test])[0]
    assert probs.min() >= 0 and probs.max() <= 1
    assert not np.allclose(probs.sum(1), 1.0)  # independent sigmoids
    ap = average_precision(y_test, probs, BEHAVIOURS)
    assert mean_average_precision(ap) > 0.8


def test_windows_zero_padded_never_cross_videos():
    a = np.arange(1, 7, dtype=np.float32)[:, None]
    b = -np.arange(1, 5, dtype=np.float32)[:, None]
    w = WindowedVideos([a, b], pad=3)
    offsets = torch.as_tensor(Conv1DParams(window=3, stride=1, channels=(1,)).offsets)
    first_b = w.gather(w.positions(1, np.array([0])), offsets)[0, 0].tolist()
    assert first_b == [0, 0, 0, -1, -2, -3, -4]
    last_a = w.gather(w.positions(0, np.array([5])), offsets)[0, 0].tolist()
    assert last_a == [3, 4, 5, 6, 0, 0, 0]
    # stride 2: offsets -4, -2, 0, 2, 4 (window // stride steps each side)
    assert Conv1DParams(window=5, stride=2, channels=(1,)).offsets.tolist() == [-4, -2, 0, 2, 4]
    assert Conv1DParams().n_steps == 101


def test_prediction_of_a_video_does_not_depend_on_its_neighbours():
    train, (x_test, _) = _data(seed=4)
    params = Conv1DParams(**{**SMALL.__dict__, "epochs": 1})
    clf = train_conv1d([x for x, _ in train], [y for _, y in train], 3, params, seed=0)
    alone = clf.predict_proba([x_test])[0]
    together = clf.predict_proba([train[0][0], x_test])[1]
    np.testing.assert_allclose(alone, together, atol=1e-6)


def test_seeds_are_reproducible_and_differ(tmp_path):
    train, (x_test, _) = _data(seed=5)
    params = Conv1DParams(**{**SMALL.__dict__, "epochs": 1})
    args = ([x for x, _ in train], [y for _, y in train], 3, params)
    p1 = train_conv1d(*args, seed=7).predict_proba([x_test])[0]
    clf = train_conv1d(*args, seed=7)
    np.testing.assert_allclose(p1, clf.predict_proba([x_test])[0], atol=1e-6)
    p3 = train_conv1d(*args, seed=8).predict_proba([x_test])[0]
    assert not np.allclose(p1, p3)
    torch.save(clf.state(), tmp_path / "m.pt")
    loaded = Conv1DClassifier.from_state(torch.load(tmp_path / "m.pt", weights_only=False))
    np.testing.assert_allclose(loaded.predict_proba([x_test])[0], p1, atol=1e-6)


def test_normaliser_fits_train_only_and_zeroes_nan():
    train = [np.array([[1.0, 5.0], [3.0, np.nan], [np.nan, 5.0]])]
    n = FeatureNormaliser.fit(train)
    np.testing.assert_allclose(n.mean, [2.0, 5.0])
    np.testing.assert_allclose(n.std, [1.0, 1.0])  # constant column -> std 1
    out = n.transform(np.array([[4.0, np.nan], [np.inf, 7.0]]))
    np.testing.assert_allclose(out, [[2.0, 0.0], [0.0, 2.0]])
    assert out.dtype == np.float32


def test_bad_inputs():
    with pytest.raises(ValueError, match="too short"):
        Conv1DParams(window=2, stride=1, channels=(8, 8, 8))
    with pytest.raises(ValueError, match="video 0: 3 feature rows but 2 targets"):
        train_conv1d([np.zeros((3, 2))], [np.zeros(2, dtype=int)], 2, SMALL)
    with pytest.raises(ValueError, match="below 2"):
        train_conv1d([np.zeros((3, 2))], [np.array([0, 1, 2])], 2, SMALL)
    with pytest.raises(ValueError, match="no labelled"):
        train_conv1d([np.zeros((3, 2))], [np.array([-1, -1, -1])], 2, SMALL)


def _budget_args(epochs=2):
    train, (x_test, _) = _data(seed=5)
    params = Conv1DParams(**{**SMALL.__dict__, "epochs": epochs})
    return ([x for x, _ in train], [y for _, y in train], 3, params), x_test


def test_a_step_budget_trains_exactly_that_many_steps():
    args, x_test = _budget_args()
    spe = args[3].steps_per_epoch(3000)
    assert spe == 47  # 46 batches of 64 and one of 56
    short = train_conv1d(*args, seed=7, steps=3)
    assert [(h["epoch"], h["steps"], h["best"]) for h in short.history] == [(0, 3, True)]
    info = {k: v for k, v in short.info.items() if k != "wall_seconds"}
    assert info == {
        "total_steps": 3,
        "steps": 3,
        "epoch": 0,
        "kept_epoch": 0,
        "stopped_by": "steps",
    }
    again = train_conv1d(*args, seed=7, steps=3)  # seeded: the same weights
    np.testing.assert_array_equal(
        short.predict_proba([x_test])[0], again.predict_proba([x_test])[0]
    )
    # A budget past the epochs' end: one more, short epoch with its own history row.
    longer = train_conv1d(*args, seed=7, steps=2 * spe + 3)
    assert [(h["epoch"], h["steps"]) for h in longer.history] == [
        (0, spe),
        (1, 2 * spe),
        (2, 2 * spe + 3),
    ]
    assert longer.info["stopped_by"] == "steps"


def test_a_budget_of_the_whole_schedule_trains_what_the_epochs_do():
    args, x_test = _budget_args()
    plain = train_conv1d(*args, seed=7)
    whole = train_conv1d(*args, seed=7, steps=2 * 47)
    assert plain.info["stopped_by"] == whole.info["stopped_by"] == "schedule"
    assert [h["steps"] for h in plain.history] == [47, 94]
    np.testing.assert_array_equal(
        plain.predict_proba([x_test])[0], whole.predict_proba([x_test])[0]
    )


def test_a_minutes_limit_stops_after_the_step_past_it(caplog):
    args, _ = _budget_args()
    with caplog.at_level("INFO", logger="classifiers.conv1d"):
        clf = train_conv1d(*args, seed=7, minutes=1e-9)  # any step takes longer
    assert [(h["epoch"], h["steps"]) for h in clf.history] == [(0, 1)]
    assert clf.info["stopped_by"] == "minutes" and clf.info["total_steps"] == 2 * 47
    assert "out of time" in caplog.text and "step 1 of 94" in caplog.text


def test_early_stopping_applies_inside_the_budget():
    from classifiers.validation import split_validation

    args, _ = _budget_args(epochs=30)
    fit_y, val = split_validation(args[1], 0.25, SMALL.window, 7)
    clf = train_conv1d(args[0], fit_y, 3, args[3], seed=7, validation=val, patience=1)
    assert clf.info["stopped_by"] == "early_stop"
    assert clf.info["epoch"] == clf.info["kept_epoch"] + 1 < 29
    assert clf.info["steps"] == clf.history[-1]["steps"] < clf.info["total_steps"]


def _whole_video(clf: Conv1DClassifier, x: np.ndarray, batch_size: int) -> np.ndarray:
    """A whole video predicted in one zero-padded array, batch by batch from its first frame.

    What ``predict_proba`` did before prediction streamed: the reference for the chunks.
    """
    data = WindowedVideos([clf.normaliser.transform(x)], clf.params.window)
    offsets = torch.as_tensor(clf.params.offsets)
    clf.net.eval()
    with torch.no_grad():
        return np.concatenate(
            [
                clf.net(data.gather(data.positions(0)[s : s + batch_size], offsets))
                .softmax(dim=1)
                .numpy()
                for s in range(0, len(x), batch_size)
            ]
        )


@pytest.mark.parametrize("chunk", [7, 50])
def test_prediction_from_chunks_equals_the_whole_video_to_the_bit(chunk):
    torch.set_num_threads(1)
    train, (x_test, _) = _data(seed=4)
    # window 15 at stride 2: the windows reach 14 frames, not 15
    params = Conv1DParams(**{**SMALL.__dict__, "window": 15, "stride": 2, "epochs": 1})
    clf = train_conv1d([x for x, _ in train], [y for _, y in train], 3, params, seed=0)
    assert clf.context_frames == 14 == params.offsets[-1]
    # 641 frames: the last batch of 64 is one frame, which the network computes otherwise
    # (another kernel, other rounding): equal to the bit only with the whole video's batches
    x = x_test[:641].copy()
    x[300:310] = np.nan  # a gap in the frames, as classifiers.features.contiguous fills it
    pieces = np.split(x, np.arange(chunk, len(x), chunk))
    for batch_size in (64, 1024):  # batches smaller and larger than the video
        whole = _whole_video(clf, x, batch_size)
        streamed = list(clf.predict_stream(iter(pieces), batch_size=batch_size))
        assert [len(p) for p in streamed[:-1]] == [min(batch_size, len(x))] * (len(streamed) - 1)
        np.testing.assert_array_equal(np.concatenate(streamed), whole)  # first and last frames too
        np.testing.assert_array_equal(clf.predict_proba([x], batch_size=batch_size)[0], whole)
    # The context matters: chunks predicted on their own differ at their borders.
    alone = np.concatenate([clf.predict_proba([p])[0] for p in pieces])
    assert np.abs(alone - whole).max() > 1e-3
