"""The predict stage: trained classifiers applied to every video, and new videos without retraining.

The projects are the toy ones of tests/stages/test_evaluate.py (stand-in segment, discover
and heatmaps stages, toy features, the real classify, predict and evaluate stages).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from bkind.project import Runner, load_project
from classifiers.features import contiguous
from pipeline.store import read_table
from stages.classify import STAGE as CLASSIFY
from stages.predict import CHUNK_FRAMES
from stages.predict import STAGE as PREDICT
from tests.stages import test_evaluate as te
from tests.stages.test_classify import GBM, SMALL, TOY_FEATURES, run_stages, write_toy_project

BEHAVIOURS = ["down", "up", "other"]


def trained_project(root: Path, run: bool = True) -> Path:
    """Videos v0, v1 (train), v2 (test), all labelled, trained and evaluated (``run``).

    The frames and features of a fourth video, ``videos/v3``, are written too, for a test to
    add it to the project.
    """
    path = write_toy_project(
        root,
        splits=("train", "train", "test", "test"),
        n=te.N,
        classify={**SMALL, "epochs": 2},
        labelled={0, 1, 2},
        frame_size=te.SIZE,
    )
    data = yaml.safe_load(path.read_text())
    data["videos"] = data["videos"][:3]
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    if run:
        run_stages(path, te.STAGES)
    return path


def manifests(work: Path) -> dict[str, bytes]:
    """The bytes of the training stages' manifests and models."""
    files = ["discover/manifest.json", "classify/manifest.json", "classify/models.pt"]
    return {f: (work / f).read_bytes() for f in files}


def test_a_new_video_runs_its_own_stages_and_prediction_only(tmp_path):
    torch.set_num_threads(1)
    path = trained_project(tmp_path)
    work = tmp_path / "work"
    before = manifests(work)
    data = yaml.safe_load(path.read_text())
    data["videos"].append({"id": "v3", "path": "videos/v3", "split": "test"})
    path.write_text(yaml.safe_dump(data, sort_keys=False))

    runner = Runner(load_project(path, stages=te.STAGES), stages=te.STAGES, check_inputs=False)
    planned = [(st.name, vid) for st, vid, _ in runner.plan()]
    assert planned == [
        ("segment", "v3"),
        ("heatmaps", "v3"),
        ("features", "v3"),
        ("predict", "v3"),
        ("evaluate", None),
    ]
    assert runner.status(CLASSIFY, None).state == "fresh"
    ran = [(m["stage"], m["video"]) for m in runner.run()]
    assert ran == planned
    assert manifests(work) == before  # discover and the classifier untouched

    table = read_table(work / "predict" / "v3.parquet", PREDICT.artifact("").spec).to_pandas()
    assert table.columns.tolist() == ["video_id", "frame", "seed", *BEHAVIOURS]
    assert len(table) == te.N * 2 and set(table.video_id) == {"v3"}
    out = work / "evaluate"
    assert set(pd.read_parquet(out / "bouts.parquet").video_id) == {"v0", "v1", "v2", "v3"}
    # v3 has no labels: a prediction-only ethogram beside the report and in it
    assert (out / "v3.ethogram.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "v2.ethogram.png").exists()  # labelled: truth against prediction
    page = (out / "report.html").read_text()
    assert "Ethograms of videos without labels: prediction (seed 1)" in page
    assert 'alt="ethogram of v3"' in page
    assert "test video v3 has no labels: its predictions are not scored" in page
    manifest = yaml.safe_load((out / "manifest.json").read_text())
    assert "evaluate/v3.ethogram.png" in [o["path"] for o in manifest["outputs"]]
    assert runner.plan() == []  # everything is fresh


def test_test_labels_do_not_make_the_classifier_stale_but_train_labels_do(tmp_path):
    torch.set_num_threads(1)
    path = trained_project(tmp_path)
    runner = lambda: Runner(  # noqa: E731
        load_project(path, stages=te.STAGES), stages=te.STAGES, check_inputs=False
    )
    test_labels = tmp_path / "labels" / "v2.parquet"
    df = pd.read_parquet(test_labels)
    df.iloc[: len(df) // 2].to_parquet(test_labels)
    assert [(st.name, vid) for st, vid, _ in runner().plan()] == [("evaluate", None)]

    train_labels = tmp_path / "labels" / "v0.parquet"
    df = pd.read_parquet(train_labels)
    df.iloc[: len(df) // 2].to_parquet(train_labels)
    r = runner()
    assert r.status(CLASSIFY, None).state == "stale"
    planned = [(st.name, vid) for st, vid, _ in r.plan()]
    assert planned[0] == ("classify", None) and ("predict", "v2") in planned


@pytest.mark.parametrize("settings", [{**SMALL, "epochs": 2}, {**GBM, "gbm_iterations": 10}])
def test_predict_writes_exactly_what_the_trained_classifiers_predict(
    tmp_path, monkeypatch, settings
):
    """The predict table equals the in-memory classifiers' predictions, bit for bit.

    The classifiers are caught as classify trains them; predict rebuilds them from models.pt.
    A gap in a video's frame numbers is predicted as NaN rows and left out of the table.
    """
    import classifiers.conv1d as conv1d
    import classifiers.gbm as gbm

    torch.set_num_threads(1)
    caught = {}
    for module, name in ((conv1d, "train_conv1d"), (gbm, "train_gbm")):
        original = getattr(module, name)

        def catch(*args, _original=original, **kwargs):
            clf = _original(*args, **kwargs)
            caught[kwargs["seed"]] = clf
            return clf

        monkeypatch.setattr(module, name, catch)
    path = write_toy_project(tmp_path, n=300, classify=settings)
    toy = tmp_path / "toy" / "v2.parquet"
    df = pd.read_parquet(toy)
    df[(df.frame < 100) | (df.frame >= 110)].to_parquet(toy)  # a gap in the test video
    run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    assert sorted(caught) == [1, 2]
    for vid in ("v0", "v1", "v2"):
        table = pd.read_parquet(tmp_path / "work" / "predict" / f"{vid}.parquet")
        features = pd.read_parquet(tmp_path / "toy" / f"{vid}.parquet").sort_values("frame")
        frames = features.frame.to_numpy(np.int64)
        values = features[["speed_a", "speed_b", "dist_ab"]].to_numpy(np.float32)
        _, matrix, rows = contiguous(frames, values, vid)
        for seed, clf in caught.items():
            expected = clf.predict_proba([matrix])[0][rows]
            got = table[table.seed == seed]
            np.testing.assert_array_equal(got.frame.to_numpy(), frames)
            np.testing.assert_array_equal(got[BEHAVIOURS].to_numpy(), expected)
    assert len(pd.read_parquet(tmp_path / "work" / "predict" / "v2.parquet")) == 2 * 290


def test_a_behaviour_only_the_test_labels_name_is_scored_with_probability_0(tmp_path):
    torch.set_num_threads(1)
    path = te.project(tmp_path, gt=False)
    labels = tmp_path / "labels" / "v2.parquet"
    df = pd.read_parquet(labels)
    df.loc[df.behavior == "up", "behavior"] = "groom"  # never seen in training
    df.to_parquet(labels)
    run_stages(path, te.STAGES)
    work = tmp_path / "work"
    assert torch.load(work / "classify" / "models.pt", weights_only=True)["behaviours"] == [
        "down",
        "up",
        "other",
    ]
    assert "groom" not in pd.read_parquet(work / "predict" / "v2.parquet").columns
    m = pd.read_parquet(work / "evaluate" / "metrics.parquet")
    ap = m[(m.metric == "AP") & (m.seed == 1)].set_index("behaviour").value
    assert list(ap.index) == ["down", "groom", "up", "other"]
    share = (df.behavior == "groom").sum() / te.N
    assert ap["groom"] == pytest.approx(share)  # a constant score: AP is the positive share
    assert np.isnan(ap["up"])  # no test frame of 'up' any more
    f1 = m[(m.metric == "F1") & (m.seed == 1)].set_index("behaviour").value
    assert f1["groom"] == 0.0  # never predicted
    page = (work / "evaluate" / "report.html").read_text()
    assert (
        "behaviour &#x27;groom&#x27; has no train label: the classifier cannot predict it" in page
    )


def test_predict_refuses_features_the_classifiers_were_not_trained_on(tmp_path):
    torch.set_num_threads(1)
    path = write_toy_project(tmp_path, n=200, classify={**SMALL, "epochs": 1, "seeds": [1]})
    toy = tmp_path / "toy" / "v2.parquet"  # the test video: classify does not read it
    pd.read_parquet(toy).rename(columns={"dist_ab": "dist_ac"}).to_parquet(toy)
    with pytest.raises(ValueError, match=r"v2\.parquet: feature columns differ from the ones"):
        run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])


def _predict_tables(work: Path) -> dict[str, pa.Table]:
    return {p.stem: pq.read_table(p) for p in sorted((work / "predict").glob("*.parquet"))}


def _gaps(toy: Path) -> None:
    """The test video's features lose their first 3 frames, 10 inside and the last 2."""
    df = pd.read_parquet(toy / "v2.parquet")
    f = df.frame
    df[(f >= 3) & ~f.between(100, 109) & (f < f.max() - 1)].to_parquet(toy / "v2.parquet")


@pytest.mark.parametrize(
    "settings",
    [
        {**SMALL, "epochs": 1, "window": 15, "stride": 2},  # windows reach 14 frames
        {**GBM, "gbm_iterations": 5, "gbm_windows": [3, 20]},
    ],
)
def test_predict_in_chunks_writes_the_table_of_one_chunk(tmp_path, monkeypatch, settings):
    """Features read 7 or 50 frames at a time give the same table, to the bit, as all at once.

    The classifiers' blocks (conv1d batches of 37 frames, gbm blocks of 64) are smaller than
    the videos; the test video has a gap and starts at frame 3.
    """
    import classifiers.gbm as gbm
    import stages.predict as predict

    torch.set_num_threads(1)
    monkeypatch.setattr(gbm, "CHUNK", 64)
    path = write_toy_project(tmp_path, n=300, classify=settings)
    data = yaml.safe_load(path.read_text())
    data["stages"]["predict"] = {"batch_size": 37}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    _gaps(tmp_path / "toy")
    work = tmp_path / "work"
    monkeypatch.setattr(predict, "CHUNK_FRAMES", 10**6)
    run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    whole = _predict_tables(work)
    assert whole["v2"].num_rows == 2 * 285
    for chunk in (7, 50):
        monkeypatch.setattr(predict, "CHUNK_FRAMES", chunk)
        shutil.rmtree(work / "predict")
        stages = [TOY_FEATURES, CLASSIFY, PREDICT]
        ran = Runner(load_project(path, stages=stages), stages=stages, check_inputs=False).run()
        assert [m["stage"] for m in ran] == ["predict"] * 3
        tables = _predict_tables(work)
        assert tables.keys() == whole.keys()
        for vid, table in tables.items():
            assert table.schema.equals(whole[vid].schema, check_metadata=True)
            assert table.equals(whole[vid]), (chunk, vid)


def test_predict_reads_only_the_frames_and_trained_columns_in_chunks(tmp_path, monkeypatch, caplog):
    """Never the whole features table: its frame column, then per seed the trained columns."""
    from pipeline.stage import StageContext

    torch.set_num_threads(1)
    path = write_toy_project(
        tmp_path, n=200, classify={**SMALL, "epochs": 1, "features": ["speed"]}
    )
    _gaps(tmp_path / "toy")
    run_stages(path, [TOY_FEATURES, CLASSIFY])
    reads = []
    iter_table, read_table = StageContext.iter_table, StageContext.read_table

    def spy_iter(self, stage, artifact="", video_id=None, columns=None, batch_rows=65_536):
        reads.append((video_id, columns, batch_rows))
        return iter_table(self, stage, artifact, video_id, columns, batch_rows)

    def spy_read(self, stage, artifact="", video_id=None):
        assert stage != "features", "predict read a whole features table"
        return read_table(self, stage, artifact, video_id)

    monkeypatch.setattr(StageContext, "iter_table", spy_iter)
    monkeypatch.setattr(StageContext, "read_table", spy_read)
    with caplog.at_level("WARNING", logger="classifiers.features"):
        run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    trained = ["frame", "speed_a", "speed_b"]
    for vid in ("v0", "v1", "v2"):
        assert [r for r in reads if r[0] == vid] == [
            (vid, ["frame"], CHUNK_FRAMES),
            (vid, trained, CHUNK_FRAMES),  # seed 1
            (vid, trained, CHUNK_FRAMES),  # seed 2
        ]
    # the gap warning of classifiers.features.contiguous, naming the file, once
    warned = [r.getMessage() for r in caplog.records if "missing from the features" in r.message]
    source = tmp_path / "work" / "features" / "v2.parquet"
    assert warned == [f"{source}: 10 frames missing from the features; treated as NaN"]
    table = pd.read_parquet(tmp_path / "work" / "predict" / "v2.parquet")
    assert table.seed.tolist() == [1] * 185 + [2] * 185  # seed by seed, frames in order
    assert table.frame.tolist()[:3] == [3, 4, 5] and table.frame.iloc[184] == 197


def test_predict_of_a_table_out_of_frame_order_and_with_duplicates(tmp_path):
    """Out of order: predicted as the sorted table (read whole); duplicates: an error naming it."""
    torch.set_num_threads(1)
    path = write_toy_project(
        tmp_path, splits=("train", "train", "test", "test"), n=200, classify={**SMALL, "epochs": 1}
    )
    toy = tmp_path / "toy"
    _gaps(toy)
    df = pd.read_parquet(toy / "v2.parquet")
    df.sample(frac=1.0, random_state=0).to_parquet(toy / "v3.parquet")  # v2 shuffled
    run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    tables = _predict_tables(tmp_path / "work")
    assert tables["v3"].drop(["video_id"]).equals(tables["v2"].drop(["video_id"]))
    pd.concat([df, df.iloc[[50]]]).sort_values("frame").to_parquet(toy / "v3.parquet")
    features = tmp_path / "work" / "features" / "v3.manifest.json"
    features.unlink()  # the stand-in features stage copies the toy table again
    with pytest.raises(ValueError, match=r"v3\.parquet: duplicate frame numbers in the features"):
        run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
    pd.concat([df, df.iloc[[50]]]).to_parquet(toy / "v3.parquet")  # and out of order
    features.unlink()
    with pytest.raises(ValueError, match=r"v3\.parquet: duplicate frame numbers in the features"):
        run_stages(path, [TOY_FEATURES, CLASSIFY, PREDICT])
