"""CalMS21 task 1 JSON import: tables, video mapping, splits, paper settings, bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from bkind.cli import main
from pipeline.formats.calms21 import KEYPOINT_NAMES, PAPER_STAGES, import_calms21, read_calms21
from pipeline.formats.pose import FormatError
from tests.pipeline.formats.conftest import (
    CALMS21_VOCAB,
    calms21_sequence,
    write_calms21_release,
    write_video,
)

VOCAB = CALMS21_VOCAB


def _sequence(n, seed, labels=None):
    rng = np.random.default_rng(seed)
    return calms21_sequence(
        rng.uniform(0, 570, (n, 2, 7, 2)),  # (T, mouse, keypoint, xy)
        rng.uniform(0, 1, (n, 2, 7)),
        labels if labels is not None else rng.integers(0, 4, n),
    )


@pytest.fixture
def calms(tmp_path):
    """A release-shaped CalMS21 folder: two train sequences, one test sequence, their videos."""
    root = tmp_path / "calms21"
    train = {
        "task1/train/mouse001_task1_annotator1": _sequence(5, 0, [3, 3, 0, 1, 2]),
        "task1/train/mouse002 task1 (b)": _sequence(4, 1),
    }
    test = {"task1/test/mouse003_task1_annotator1": _sequence(3, 2)}
    # Each video as long as its sequence and as large as CalMS21's (coordinates up to 570 px).
    lengths = {name: len(seq["keypoints"]) for name, seq in {**train, **test}.items()}
    write_calms21_release(
        root,
        {"train": train, "test": test},
        lambda path, split, name: write_video(path, lengths[name], size=(1024, 576)),
    )
    return root, train, test


def test_read_calms21_shapes_and_coordinates(calms):
    root, train, _ = calms
    seqs = read_calms21(root / "calms21_task1_train.json")
    assert [s.name for s in seqs] == list(train)
    s = seqs[0]
    assert s.pose.xy.shape == (5, 2, 7, 2)
    assert s.pose.keypoint_names == KEYPOINT_NAMES
    kp = np.asarray(train[s.name]["keypoints"])
    np.testing.assert_allclose(s.pose.xy[2, 1, 6], kp[2, 1, :, 6])  # intruder tail base
    np.testing.assert_allclose(s.pose.scores, train[s.name]["scores"])
    assert s.behaviors == ["other", "other", "attack", "investigation", "mount"]


def test_import_calms21_project(calms, tmp_path):
    root, train, test = calms
    out = tmp_path / "proj"
    doc = yaml.safe_load(import_calms21(root, out).read_text())
    assert doc["agents"] == 2
    assert doc["stages"] == PAPER_STAGES
    assert doc["stages"]["segment"] == {"polarity": "both"}  # a black and a white mouse
    assert doc["stages"]["discover"] == {
        "keypoints": 10,
        "image_size": 256,
        "frame_gap": 6,
        "batch_size": 5,
        "lr": 0.001,
    }
    ids = {v["id"]: v for v in doc["videos"]}
    assert set(ids) == {
        "mouse001_task1_annotator1",
        "mouse002_task1_b_",
        "mouse003_task1_annotator1",
    }
    assert ids["mouse003_task1_annotator1"]["split"] == "test"
    assert ids["mouse001_task1_annotator1"]["split"] == "train"
    assert ids["mouse001_task1_annotator1"]["fps"] == 30.0
    assert ids["mouse002_task1_b_"]["path"] == str(
        (root / "task1_videos_mp4" / "train" / "mouse002 task1 (b).mp4").resolve()
    )
    sources = pd.read_csv(out / "sources.csv")
    assert "calms21_task1_train.json:task1/train/mouse002 task1 (b)" in sources.source.tolist()

    gt = pd.read_parquet(out / ids["mouse001_task1_annotator1"]["keypoints_gt"])
    assert len(gt) == 5 * 2 * 7
    assert gt.keypoint.unique().tolist() == KEYPOINT_NAMES
    kp = np.asarray(train["task1/train/mouse001_task1_annotator1"]["keypoints"])
    r = gt[(gt.frame == 4) & (gt.agent == 1) & (gt.keypoint == "neck")].iloc[0]
    assert (r.x, r.y) == pytest.approx((kp[4, 0, 0, 3], kp[4, 0, 1, 3]), abs=1e-3)
    labels = pd.read_parquet(out / ids["mouse001_task1_annotator1"]["labels"])
    assert labels.frame.tolist() == [2, 3, 4]
    assert labels.behavior.tolist() == ["attack", "investigation", "mount"]
    assert str(labels.frame.dtype) == "int32"


def test_import_validates_with_load_project(calms, tmp_path):
    from bkind.project import load_project
    from stages.discover import STAGE as DISCOVER
    from stages.segment import STAGE as SEGMENT

    root, _, _ = calms
    project = load_project(import_calms21(root, tmp_path / "proj"), stages=[SEGMENT, DISCOVER])
    assert len(project.videos) == 3 and project.agents == 2
    assert [v.split for v in project.videos].count("test") == 1
    assert all(v.labels is not None and v.keypoints_gt is not None for v in project.videos)


def test_missing_videos_are_listed_and_skipped_only_with_flag(calms, tmp_path):
    root, _, _ = calms
    (root / "task1_videos_mp4" / "test" / "mouse003_task1_annotator1.mp4").unlink()
    with pytest.raises(
        FormatError,
        match=r"1 CalMS21 sequence.*test/mouse003_task1_annotator1.*--skip-missing-videos",
    ):
        import_calms21(root, tmp_path / "p1")
    path = import_calms21(root, tmp_path / "p2", skip_missing_videos=True)
    assert len(yaml.safe_load(path.read_text())["videos"]) == 2
    # videos elsewhere: --videos points at the folder holding task1_videos_mp4
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (root / "task1_videos_mp4").rename(moved / "task1_videos_mp4")
    with pytest.raises(FormatError, match="have no video"):
        import_calms21(root, tmp_path / "p3")
    path = import_calms21(root, tmp_path / "p4", videos_dir=moved, skip_missing_videos=True)
    assert len(yaml.safe_load(path.read_text())["videos"]) == 2


def test_other_task_truncated_and_incomplete_files(tmp_path):
    bad = tmp_path / "calms21_task2_train.json"
    bad.write_text(json.dumps({"annotator-id_1": {"s": _sequence(2, 0)}}))
    with pytest.raises(
        FormatError, match=r"calms21_task2_train\.json: missing key 'annotator-id_0'"
    ):
        read_calms21(bad)
    task3 = tmp_path / "calms21_task3_train.json"
    task3.write_text(json.dumps({"approach": {"annotator-id_0": {}}}))
    with pytest.raises(FormatError, match="missing key 'annotator-id_0'"):
        read_calms21(task3)
    full = json.dumps({"annotator-id_0": {"s": _sequence(3, 0)}})
    cut = tmp_path / "calms21_task1_train.json"
    cut.write_text(full[: len(full) // 2])
    with pytest.raises(FormatError, match=r"calms21_task1_train\.json: not valid JSON.*truncated"):
        read_calms21(cut)
    seq = _sequence(3, 0)
    del seq["annotations"]
    cut.write_text(json.dumps({"annotator-id_0": {"s1": seq}}))
    with pytest.raises(FormatError, match=r"sequence 's1': missing key 'annotations'"):
        read_calms21(cut)
    seq = _sequence(3, 0)
    seq["keypoints"] = np.zeros((3, 2, 7, 2)).tolist()  # xy and keypoint axes swapped
    cut.write_text(json.dumps({"annotator-id_0": {"s1": seq}}))
    with pytest.raises(FormatError, match=r"'keypoints' has shape \(3, 2, 7, 2\)"):
        read_calms21(cut)
    seq = _sequence(3, 0)
    seq["metadata"]["vocab"] = {"approach": 0, "other": 1}
    cut.write_text(json.dumps({"annotator-id_0": {"s1": seq}}))
    with pytest.raises(FormatError, match="not task 1's"):
        read_calms21(cut)
    assert main(["import", "calms21", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p")]) == 1
