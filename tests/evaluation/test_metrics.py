import math
import warnings

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import average_precision_score, f1_score

from evaluation.metrics import (
    UndefinedMetricWarning,
    average_precision,
    confusion,
    f1_scores,
    macro_f1,
    mean_average_precision,
    mean_std,
    metrics_frame,
    pr_curve,
    score_seeds,
)
from pipeline.labels import behaviour_vocabulary, labels_to_targets

BEHAVIOURS = ["attack", "mount", "other"]


def test_average_precision_hand_computed():
    # attack: positives at ranks 1 and 3 -> precision 1 at recall 1/2, 2/3 at recall 1.
    y = np.array([0, 2, 0, 2])
    probs = np.array(
        [[0.9, 0.0, 0.1], [0.8, 0.1, 0.1], [0.7, 0.2, 0.1], [0.1, 0.0, 0.9]], dtype=float
    )
    with pytest.warns(UndefinedMetricWarning, match="mount"):
        ap = average_precision(y, probs, BEHAVIOURS)
    assert ap["attack"] == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    # other has tied scores: defer to sklearn's tie handling.
    assert ap["other"] == pytest.approx(average_precision_score([0, 1, 0, 1], probs[:, 2]))
    assert math.isnan(ap["mount"])
    # MAP leaves out 'other' and the undefined 'mount'.
    assert mean_average_precision(ap) == pytest.approx(ap["attack"])


def test_perfect_and_reversed_ranking():
    y = np.array([0, 0, 1, 1, 2, 2])
    perfect = np.eye(3)[y] * 0.8 + 0.1
    ap = average_precision(y, perfect, BEHAVIOURS)
    assert all(v == pytest.approx(1.0) for v in ap.values())
    assert mean_average_precision(ap) == pytest.approx(1.0)
    # attack scored highest on the non-attack frames: AP = mean precision at its hits (ranks 5, 6).
    reversed_ = np.zeros((6, 3))
    reversed_[:, 0] = [0.1, 0.2, 0.9, 0.8, 0.7, 0.6]
    reversed_[:, 1:] = 0.5
    assert average_precision(y, reversed_, BEHAVIOURS)["attack"] == pytest.approx(
        (1 / 5 + 2 / 6) / 2
    )


def test_against_sklearn_random():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, size=500)
    probs = rng.dirichlet(np.ones(3), size=500)
    ap = average_precision(y, probs, BEHAVIOURS)
    for c, b in enumerate(BEHAVIOURS):
        assert ap[b] == pytest.approx(average_precision_score(y == c, probs[:, c]))
    assert mean_average_precision(ap) == pytest.approx((ap["attack"] + ap["mount"]) / 2)
    f1 = f1_scores(y, probs, BEHAVIOURS)
    ref = f1_score(y, probs.argmax(1), average=None, labels=[0, 1, 2])
    assert [f1[b] for b in BEHAVIOURS] == pytest.approx(list(ref))
    assert macro_f1(f1) == pytest.approx(ref[:2].mean())


def test_f1_hand_computed_and_multilabel():
    y = np.array([0, 0, 1, 2, 2])
    pred = np.array([0, 1, 1, 2, 0])  # attack: TP1 FP1 FN1 -> 0.5; mount: TP1 FP1 -> 2/3
    probs = np.eye(3)[pred]
    f1 = f1_scores(y, probs, BEHAVIOURS)
    assert f1["attack"] == pytest.approx(0.5)
    assert f1["mount"] == pytest.approx(2 / 3)
    assert f1["other"] == pytest.approx(2 / 3)
    # Multi-label: thresholds at 0.5, several behaviours may be on at once.
    truth = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    probs = np.array([[0.9, 0.6, 0.1], [0.2, 0.7, 0.1], [0.1, 0.1, 0.8]])
    f1 = f1_scores(truth, probs, BEHAVIOURS, multilabel=True)
    assert f1["attack"] == pytest.approx(2 / 3)  # TP1 FN1
    assert f1["mount"] == pytest.approx(2 / 3)  # TP1 FP1
    assert f1["other"] == pytest.approx(1.0)


def test_absent_behaviour_is_nan_with_warning_never_zero():
    y = np.array([0, 2, 2])
    probs = np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]])
    with pytest.warns(UndefinedMetricWarning, match="mount"):
        f1 = f1_scores(y, probs, BEHAVIOURS)
    assert math.isnan(f1["mount"])
    with pytest.warns(UndefinedMetricWarning, match="mount") as record:
        df = score_seeds(y, {1: probs, 2: probs}, BEHAVIOURS)
    # one warning for the whole call, not one per seed and metric
    assert sum(issubclass(w.category, UndefinedMetricWarning) for w in record) == 1
    mount = df[(df.behaviour == "mount") & df.metric.isin(["AP", "F1"])]
    assert len(mount) == 4 and mount.value.isna().all()
    assert mean_average_precision({"attack": math.nan, "other": 1.0}) != 0
    assert math.isnan(mean_average_precision({"attack": math.nan, "other": 1.0}))


def test_score_seeds_rows_and_mean_std():
    rng = np.random.default_rng(1)
    y = rng.integers(0, 3, size=200)
    seeds = {s: rng.dirichlet(np.ones(3), size=200) for s in (42, 43, 44)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        df = score_seeds(y, seeds, BEHAVIOURS, split="test")
    assert list(df.columns) == ["split", "metric", "behaviour", "seed", "value"]
    assert str(df.seed.dtype) == "Int32" and df.value.dtype == np.float64
    maps = df[df.metric == "MAP"].set_index("seed").value
    assert len(maps) == 3
    for s, probs in seeds.items():
        assert maps[s] == pytest.approx(
            mean_average_precision(average_precision(y, probs, BEHAVIOURS))
        )
    mean = df[(df.metric == "MAP_mean")].value.item()
    std = df[(df.metric == "MAP_std")].value.item()
    assert mean == pytest.approx(maps.mean())
    assert std == pytest.approx(maps.std(ddof=1))
    ap_mean = df[(df.metric == "AP_mean") & (df.behaviour == "attack")]
    assert ap_mean.seed.isna().all() and len(ap_mean) == 1


def test_mean_std_edge_cases():
    assert mean_std([1.0, 3.0]) == pytest.approx((2.0, math.sqrt(2)))
    m, s = mean_std([2.0, math.nan])
    assert m == 2.0 and math.isnan(s)
    assert all(math.isnan(v) for v in mean_std([]))


def test_labels_to_targets_and_vocabulary():
    labels = pd.DataFrame({"frame": [1, 2, 5], "behavior": ["mount", "attack", "attack"]})
    vocab = behaviour_vocabulary(["mount", "attack", "other", "attack"])
    assert vocab == ["attack", "mount", "other"]
    t = labels_to_targets(labels, np.arange(6), vocab)
    assert t.tolist() == [2, 1, 0, 2, 2, 0]
    both = pd.concat([labels, pd.DataFrame({"frame": [1], "behavior": ["attack"]})])
    with pytest.raises(ValueError, match="frame 1 has several"):
        labels_to_targets(both, np.arange(6), vocab, source="x.parquet")
    m = labels_to_targets(both, np.arange(6), vocab, multilabel=True)
    assert m[1].tolist() == [1, 1, 0] and m[0].tolist() == [0, 0, 1]
    with pytest.raises(ValueError, match="not in the vocabulary.*'rear'"):
        labels_to_targets(pd.DataFrame({"frame": [0], "behavior": ["rear"]}), np.arange(3), vocab)


def test_confusion_and_pr_curve():
    y = np.array([0, 0, 1, 2])
    probs = np.eye(3)[[0, 1, 1, 2]]
    cm = confusion(y, probs, BEHAVIOURS)
    assert cm.tolist() == [[1, 1, 0], [0, 1, 0], [0, 0, 1]]
    precision, recall = pr_curve(y, probs, BEHAVIOURS, "attack")
    assert recall[0] == 1.0 and precision[-1] == 1.0
    assert pr_curve(np.array([0, 2]), np.eye(3)[[0, 2]], BEHAVIOURS, "mount") is None


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        average_precision(np.array([0, 1]), np.ones((2, 2)), BEHAVIOURS)
    with pytest.raises(ValueError, match="NaN"):
        average_precision(np.array([0, 1]), np.full((2, 3), np.nan), BEHAVIOURS)
    assert list(metrics_frame([("test", "MAP", None, None, 0.5)]).columns)[-1] == "value"
