"""The classify stage on a toy project, with a stand-in features stage."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from bkind.project import Runner, load_project
from classifiers.conv1d import Conv1DClassifier
from evaluation.metrics import average_precision
from pipeline.stage import Artifact, Stage
from pipeline.store import read_table
from stages.classify import STAGE as CLASSIFY
from stages.predict import STAGE as PREDICT

FEATURES_SCHEMA = pa.schema([("video_id", pa.string()), ("frame", pa.int32())])


@dataclass(frozen=True)
class ToyFeaturesConfig:
    pass


def toy_features(ctx) -> None:
    """Stand-in for the features stage: copies ``toy/<video>.parquet`` beside the project."""
    df = pd.read_parquet(ctx.project.path.parent / "toy" / f"{ctx.video.id}.parquet")
    df["video_id"] = ctx.video.id
    ctx.write_table("", df)


TOY_FEATURES = Stage(
    name="features",
    upstream=(),
    per_video=True,
    config=ToyFeaturesConfig,
    artifacts=(Artifact("", FEATURES_SCHEMA, extra_columns=pa.float32()),),
    run="tests.stages.test_classify:toy_features",
    code=("tests.stages.test_classify",),
)

SMALL = {
    "seeds": [1, 2],
    "window": 16,
    "stride": 1,
    "channels": [16, 16, 16],
    "epochs": 4,
    "batch_size": 64,
    "dropout": 0.1,
}


def toy_sequence(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Features (n, 3) and behaviour names: 'up' / 'down' are fast / slow oscillations."""
    x = (0.5 * rng.normal(size=(n, 3))).astype(np.float32)
    y = np.array(["other"] * n, dtype=object)
    t = int(rng.integers(5, 40))
    while t < n - 30:
        up, length = bool(rng.integers(0, 2)), int(rng.integers(15, 30))
        period = 4 if up else 10
        x[t : t + length, 0] += 1.5 * np.sin(2 * np.pi * np.arange(length) / period)
        y[t : t + length] = "up" if up else "down"
        t += length + int(rng.integers(20, 50))
    return x, y


def write_toy_project(
    root: Path,
    splits=("train", "train", "test"),
    n=1200,
    classify=None,
    labelled=None,
    extra_video_keys=None,
    frame_size=None,
) -> Path:
    """Write toy features, labels, videos and a project YAML; returns the YAML path.

    With ``frame_size`` (width, height) each video is a folder of grey PNG frames, else a
    placeholder file (the classify stage never opens videos).
    """
    rng = np.random.default_rng(0)
    entries = []
    for i, split in enumerate(splits):
        vid = f"v{i}"
        x, y = toy_sequence(n, rng)
        for sub in ("videos", "labels", "toy"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        df = pd.DataFrame(x, columns=["speed_a", "speed_b", "dist_ab"])
        df.insert(0, "frame", np.arange(n, dtype=np.int32))
        df.to_parquet(root / "toy" / f"{vid}.parquet")
        if frame_size is None:
            video = f"videos/{vid}.txt"
            (root / video).write_text("placeholder\n")
        else:
            video = f"videos/{vid}"
            (root / video).mkdir()
            frame = np.full((frame_size[1], frame_size[0], 3), 90, np.uint8)
            for f in range(n):
                cv2.imwrite(str(root / video / f"{f:05d}.png"), frame)
        keep = y != "other"
        labels = pd.DataFrame(
            {
                "video_id": vid,
                "frame": np.flatnonzero(keep).astype(np.int32),
                "behavior": y[keep].astype(str),
            }
        )
        labels.to_parquet(root / "labels" / f"{vid}.parquet")
        entry = {"id": vid, "path": video, "split": split}
        if labelled is None or i in labelled:
            entry["labels"] = f"labels/{vid}.parquet"
        entry.update((extra_video_keys or {}).get(vid, {}))
        entries.append(entry)
    data = {
        "workdir": "work",
        "agents": 2,
        "device": "cpu",
        "videos": entries,
        "stages": {"classify": classify or SMALL},
    }
    path = root / "project.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_stages(path: Path, stages, check_inputs: bool = False) -> Runner:
    # The toy projects' videos may be placeholder files, which the input check cannot probe
    # (it is tested on real videos in tests/test_bad_inputs.py).
    runner = Runner(load_project(path, stages=stages), stages=stages, check_inputs=check_inputs)
    runner.run()
    return runner


def test_classify_stage_writes_contract_tables(tmp_path):
    torch.set_num_threads(1)
    path = write_toy_project(tmp_path)
    run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    out = tmp_path / "work" / "classify"
    behaviours = ["down", "up", "other"]
    tables = {}
    for vid in ("v0", "v1", "v2"):
        t = read_table(tmp_path / "work" / "predict" / f"{vid}.parquet", PREDICT.artifact("").spec)
        assert t.column_names == ["video_id", "frame", "seed", *behaviours]
        assert t.schema.field("frame").type == pa.int32()
        assert t.schema.field("up").type == pa.float32()
        df = t.to_pandas()
        assert len(df) == 1200 * 2 and sorted(df.seed.unique()) == [1, 2]
        np.testing.assert_allclose(df[behaviours].sum(axis=1), 1.0, rtol=1e-5)
        tables[vid] = df
    hist = pq.read_table(out / "history.parquet").to_pandas()
    assert len(hist) == 2 * 4
    assert hist.columns.tolist() == [
        "seed",
        "epoch",
        "steps",
        "loss",
        "val_loss",
        "best",
        "seconds",
    ]
    # 2400 train frames in batches of 64: 38 steps an epoch, 4 epochs (the CPU's auto budget
    # keeps a schedule this short whole).
    assert hist.groupby("seed").steps.apply(list).tolist() == [[38, 76, 114, 152]] * 2
    assert hist["val_loss"].isna().all() and hist.groupby("seed").best.sum().tolist() == [1, 1]
    assert len(pd.read_parquet(out / "thresholds.parquet")) == 0  # no validation share
    assert (hist.groupby("seed").loss.last() < hist.groupby("seed").loss.first()).all()

    # held-out video: the wiring (features -> windows -> labels -> columns) is right
    labels = pd.read_parquet(tmp_path / "labels" / "v2.parquet")
    truth = np.full(1200, 2)
    truth[labels.frame] = [behaviours.index(b) for b in labels.behavior]
    test = tables["v2"][tables["v2"].seed == 1].sort_values("frame")
    ap = average_precision(truth, test[behaviours].to_numpy(), behaviours)
    assert ap["up"] > 0.8 and ap["down"] > 0.8, ap

    # the saved models reproduce the written probabilities
    blob = torch.load(out / "models.pt", weights_only=True)
    assert blob["behaviours"] == behaviours and blob["features"] == [
        "speed_a",
        "speed_b",
        "dist_ab",
    ]
    clf = Conv1DClassifier.from_state(blob["models"][1])
    x = pd.read_parquet(tmp_path / "toy" / "v2.parquet")[blob["features"]].to_numpy()
    np.testing.assert_allclose(clf.predict_proba([x])[0], test[behaviours].to_numpy(), atol=1e-5)


def test_feature_selection_by_prefix(tmp_path):
    path = write_toy_project(
        tmp_path, n=300, classify={**SMALL, "epochs": 1, "seeds": [3], "features": ["dist"]}
    )
    runner = run_stages(path, [TOY_FEATURES, CLASSIFY])
    manifest = yaml.safe_load((tmp_path / "work" / "classify" / "manifest.json").read_text())
    assert manifest["info"]["n_features"] == 1
    blob = torch.load(tmp_path / "work" / "classify" / "models.pt", weights_only=False)
    assert blob["features"] == ["dist_ab"]
    assert runner.status(CLASSIFY, None).state == "fresh"


def test_bad_projects_fail_clearly(tmp_path):
    few = {**SMALL, "epochs": 1, "seeds": [1]}
    path = write_toy_project(tmp_path / "a", n=200, classify=few, labelled={2})
    with pytest.raises(ValueError, match="labels for at least one train video"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])

    path = write_toy_project(tmp_path / "b", n=200, classify={**few, "features": ["nope"]})
    with pytest.raises(ValueError, match=r"v0\.parquet: no feature column starts with"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])

    path = write_toy_project(tmp_path / "c", n=200, classify=few)
    bad = pd.DataFrame({"video_id": "v0", "frame": [3], "behavior": ["seed"]})
    bad.to_parquet(tmp_path / "c" / "labels" / "v0.parquet")
    with pytest.raises(ValueError, match="reserved"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])

    path = write_toy_project(tmp_path / "d", n=200, classify=few)
    other = pd.DataFrame({"video_id": "zz", "frame": [3], "behavior": ["up"]})
    other.to_parquet(tmp_path / "d" / "labels" / "v1.parquet")
    with pytest.raises(ValueError, match=r"v1\.parquet: no rows for video 'v1'"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])


GBM = {"classifier": "gbm", "seeds": [1, 2], "gbm_windows": [3, 8], "gbm_iterations": 30}


def test_gbm_classifier_through_the_stage(tmp_path):
    from classifiers.gbm import GBMClassifier

    path = write_toy_project(tmp_path, classify=GBM)
    run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    out = tmp_path / "work" / "classify"
    behaviours = ["down", "up", "other"]
    df = read_table(
        tmp_path / "work" / "predict" / "v2.parquet", PREDICT.artifact("").spec
    ).to_pandas()
    assert df.columns.tolist() == ["video_id", "frame", "seed", *behaviours]
    labels = pd.read_parquet(tmp_path / "labels" / "v2.parquet")
    truth = np.full(1200, 2)
    truth[labels.frame] = [behaviours.index(b) for b in labels.behavior]
    by_seed = {s: d.sort_values("frame")[behaviours].to_numpy() for s, d in df.groupby("seed")}
    ap = average_precision(truth, by_seed[1], behaviours)
    assert ap["up"] > 0.8 and ap["down"] > 0.8, ap
    # The seeds train on different frames (seed mod gbm_train_stride), so they differ.
    assert not np.allclose(by_seed[1], by_seed[2])
    manifest = yaml.safe_load((out / "manifest.json").read_text())
    assert manifest["info"]["classifier"] == "gbm"
    assert manifest["info"]["class_weight"] == "balanced"  # auto: balanced for gbm
    # The models load without pickle and reproduce the written probabilities.
    blob = torch.load(out / "models.pt", weights_only=True)
    assert blob["classifier"] == "gbm"
    clf = GBMClassifier.from_state(blob["models"][1])
    x = pd.read_parquet(tmp_path / "toy" / "v2.parquet")[blob["features"]].to_numpy()
    np.testing.assert_allclose(clf.predict_proba([x])[0], by_seed[1], atol=1e-6)


def test_gbm_says_that_the_step_budget_is_not_its_own(tmp_path, caplog):
    path = write_toy_project(tmp_path, n=300, classify={**GBM, "seeds": [1], "steps": 5})
    with caplog.at_level("WARNING", logger="stages.classify"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])
    assert "gbm trains gbm_iterations" in caplog.text
    hist, info = _classify_info(tmp_path)
    assert hist.steps.tolist() == hist.epoch.tolist() == [30]  # its boosting iterations
    assert "budget" not in info and info["wall_seconds"] > 0


def test_class_weights_change_the_loss_on_an_imbalanced_set():
    from classifiers.conv1d import Conv1DParams, loss_function

    y = torch.tensor([0] * 95 + [1] * 5)
    logits = torch.zeros(100, 3)
    logits[:, 0] = 2.0  # confident in the common class
    plain = loss_function(y, 3, Conv1DParams(class_weight="none"))(logits, y)
    weighted = loss_function(y, 3, Conv1DParams(class_weight="balanced"))(logits, y)
    # The rare class's errors weigh 19x the common class's: the mean loss rises.
    assert float(weighted) > 2 * float(plain)
    ml = torch.zeros(100, 3)
    ml[:5, 1] = 1
    pos = loss_function(ml, 3, Conv1DParams(multilabel=True, class_weight="balanced"))
    # negatives / positives; a behaviour with no positive frame divides by 1
    assert pos.pos_weight.tolist() == pytest.approx([100, 95 / 5, 100])


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"classifier": "gbm", "multilabel": True}, r"stages\.classify: multilabel: is for"),
        ({"classifier": "gbm", "gbm_windows": [0]}, r"stages\.classify: windows must be"),
        ({"class_weight": "sometimes"}, r"stages\.classify\.class_weight"),
        ({"window": 2, "channels": [8, 8, 8]}, r"stages\.classify: a window of 5 steps"),
        ({"steps": 0}, r"stages\.classify: steps: must be >= 1 or auto, got 0"),
        ({"minutes": 0}, r"stages\.classify: minutes: must be positive, got 0"),
        ({"steps": "all"}, r"stages\.classify\.steps"),
    ],
)
def test_classifier_settings_are_checked_when_the_project_loads(tmp_path, settings, message):
    from pipeline.config import ProjectError

    path = write_toy_project(tmp_path, n=50, classify={**SMALL, **settings})
    with pytest.raises(ProjectError, match=message):
        load_project(path, stages=[TOY_FEATURES, CLASSIFY])


def test_a_validation_share_stops_early_and_chooses_thresholds(tmp_path):
    settings = {**SMALL, "epochs": 12, "validation": 0.25, "patience": 2}
    path = write_toy_project(tmp_path, classify=settings)
    run_stages(path, [TOY_FEATURES, CLASSIFY])
    out = tmp_path / "work" / "classify"
    hist = pd.read_parquet(out / "history.parquet")
    assert hist["val_loss"].notna().all()
    manifest = yaml.safe_load((out / "manifest.json").read_text())
    kept = manifest["info"]["epochs_kept"]
    for seed, rows in hist.groupby("seed"):
        best = rows[rows.best]
        assert len(best) == 1 and best.val_loss.iloc[0] == rows.val_loss.min()
        assert kept[str(seed)] == int(best.epoch.iloc[0])
    th = pd.read_parquet(out / "thresholds.parquet")
    assert sorted(th.seed.unique()) == [1, 2] and set(th.behaviour) == {"down", "up", "other"}
    chosen = th[th.behaviour != "other"]
    assert chosen.threshold.between(0, 1).all() and (chosen.validation_f1 > 0.5).all(), th
    blob = torch.load(out / "models.pt", weights_only=True)
    assert len(blob["models"][1]["thresholds"]) == 3


def _classify_info(tmp_path) -> tuple[pd.DataFrame, dict]:
    out = tmp_path / "work" / "classify"
    manifest = json.loads((out / "manifest.json").read_text())
    return pd.read_parquet(out / "history.parquet"), manifest["info"]


def test_a_number_of_steps_trains_exactly_that_many(tmp_path):
    path = write_toy_project(tmp_path, n=300, classify={**SMALL, "steps": 3})
    run_stages(path, [TOY_FEATURES, CLASSIFY])
    hist, info = _classify_info(tmp_path)
    # 600 train frames in batches of 64: 10 steps an epoch; 3 steps end in the first.
    assert hist[["seed", "epoch", "steps", "best"]].values.tolist() == [
        [1, 0, 3, True],
        [2, 0, 3, True],
    ]
    assert info["budget"] == {"steps": 3, "minutes": None}
    assert info["total_steps"] == info["steps"] == {"1": 3, "2": 3}
    assert info["epochs_stopped"] == info["epochs_kept"] == {"1": 0, "2": 0}
    assert info["stopped_by"] == "steps" and info["stopped_by_seed"] == {"1": "steps", "2": "steps"}
    assert info["wall_seconds"] > 0


def test_auto_steps_on_a_cpu_are_capped(tmp_path, monkeypatch, caplog):
    import stages.classify

    monkeypatch.setattr(stages.classify, "CPU_CLASSIFY_STEPS", 15)
    path = write_toy_project(tmp_path, n=300, classify=SMALL)
    with caplog.at_level("INFO", logger="stages.classify"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])
    hist, info = _classify_info(tmp_path)
    assert hist[hist.seed == 1][["epoch", "steps"]].values.tolist() == [[0, 10], [1, 15]]
    assert info["budget"] == {"steps": "auto", "minutes": None}
    assert info["total_steps"] == info["steps"] == {"1": 15, "2": 15}
    assert info["epochs_stopped"] == {"1": 1, "2": 1} and info["stopped_by"] == "steps"
    assert "steps auto on cpu: 15 steps, not the 40 of 4 epochs x 10" in caplog.text

    cfg = stages.classify.ClassifyConfig()
    assert cfg.total_steps(10, "cpu") == 15 and cfg.total_steps(10, "cuda") == 150
    assert cfg.total_steps(1, "cpu") == 15  # a schedule shorter than the cap is kept whole
    assert stages.classify.ClassifyConfig(steps=500).total_steps(10, "cpu") == 500


def test_a_minutes_limit_stops_every_seed_and_says_so(tmp_path, caplog):
    path = write_toy_project(tmp_path, n=300, classify={**SMALL, "minutes": 1e-9})
    with caplog.at_level("INFO"):
        run_stages(path, [TOY_FEATURES, CLASSIFY])
    hist, info = _classify_info(tmp_path)
    assert hist.steps.tolist() == [1, 1]  # each seed's share is spent after its first step
    assert info["budget"] == {"steps": "auto", "minutes": 1e-9}
    assert info["steps"] == {"1": 1, "2": 1} and info["total_steps"] == {"1": 40, "2": 40}
    assert info["stopped_by"] == "minutes"
    assert caplog.text.count("out of time") == 2
    assert "classify: stopped by the 1e-09-minute limit" in caplog.text
