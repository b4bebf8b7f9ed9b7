"""Fly vs. Fly / FlyTracker import: track and actions .mat files (v5 and v7.3), splits, errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.io
import yaml

from bkind.cli import main
from pipeline.formats.flyvsfly import PAPER_STAGES, import_flyvsfly, read_actions, read_track
from pipeline.formats.pose import FormatError
from tests.pipeline.formats.conftest import (
    FLYTRACKER_NAMES,
    cell,
    write_flytracker_movie,
    write_mat73,
    write_video,
)

NAMES = FLYTRACKER_NAMES
KP = ["body", "wing l", "wing r"] + [f"leg {i}" for i in range(1, 7)]
BEHS = ["lunge", "wing threat", "tussle"]


def _data(n_frames, seed):
    rng = np.random.default_rng(seed)
    data = rng.uniform(0, 500, (2, n_frames, len(NAMES)))
    data[1, 2, NAMES.index("leg 3 x")] = np.nan
    data[1, 2, NAMES.index("leg 3 y")] = np.nan
    return data


def _bouts(n_frames):
    """{n_flies, n_behs} cells of [start, end, flag] (1-based, inclusive)."""
    b = np.empty((2, 3), dtype=object)
    b[0, 0] = np.array([[2.0, 3.0, 0.0], [n_frames - 1.0, n_frames + 5.0, 1.0]])  # 2nd clipped
    b[0, 1] = np.zeros((0, 0))
    b[0, 2] = np.array([[1.0, 2.0, 0.0]])
    b[1, 0] = np.zeros((0, 0))
    b[1, 1] = np.array([[3.0, 3.0, 0.0]])
    b[1, 2] = np.array([[2.0, 2.0, 0.0]])  # same frame as fly 1's tussle: one row
    return b


def _write_movie(folder, movie, n_frames, seed, v73=False, actions=True):
    data = _data(n_frames, seed)
    write_flytracker_movie(
        folder,
        movie,
        data,
        BEHS if actions else None,
        _bouts(n_frames) if actions else None,
        v73=v73,
    )
    write_video(folder / f"{movie}.avi", n_frames, size=(512, 512))  # the tracks' extent
    return data


@pytest.mark.parametrize("v73", [False, True])
def test_read_track_and_actions(tmp_path, v73):
    data = _write_movie(tmp_path, "m", 8, 0, v73=v73)
    track = read_track(tmp_path / "m_track.mat")
    assert track.names == NAMES
    np.testing.assert_allclose(track.data, data)
    pose = track.pose()
    assert pose.keypoint_names == KP
    assert pose.xy.shape == (8, 2, 9, 2)
    np.testing.assert_allclose(pose.xy[5, 1, 1], data[1, 5, [9, 10]])  # fly 2 left wing
    assert np.isnan(pose.xy[2, 1, KP.index("leg 3")]).all()
    behs, frames, names = read_actions(tmp_path / "m_actions.mat", 2, 8)
    assert behs == BEHS
    rows = sorted(zip(frames.tolist(), names, strict=True))
    assert rows == sorted(
        [
            (1, "lunge"),
            (2, "lunge"),
            (6, "lunge"),
            (7, "lunge"),
            (0, "tussle"),
            (1, "tussle"),
            (2, "wing threat"),
            (1, "tussle"),
        ]
    )


def test_import_flyvsfly_project(tmp_path):
    root = tmp_path / "fvf"
    d1 = _write_movie(root / "train" / "Aggression" / "movie1", "movie1", 8, 1)
    _write_movie(root / "test" / "movie 2", "movie 2", 6, 2, v73=True)
    _write_movie(root / "validation" / "m3", "m3", 5, 3, actions=False)
    out = tmp_path / "proj"
    doc = yaml.safe_load(import_flyvsfly(root, out).read_text())
    assert doc["agents"] == 2
    assert doc["stages"] == PAPER_STAGES
    assert doc["stages"]["discover"] == {"keypoints": 10, "frame_gap": 3}
    assert doc["stages"]["classify"] == {"multilabel": True}
    ids = {v["id"]: v for v in doc["videos"]}
    assert set(ids) == {
        "test_movie_2_movie_2",
        "train_Aggression_movie1_movie1",
        "validation_m3_m3",
    }
    assert ids["test_movie_2_movie_2"]["split"] == "test"
    assert ids["train_Aggression_movie1_movie1"]["split"] == "train"
    assert ids["validation_m3_m3"]["split"] == "train"
    assert "labels" not in ids["validation_m3_m3"]
    from bkind.project import load_project
    from stages.classify import STAGE as CLASSIFY
    from stages.discover import STAGE as DISCOVER

    project = load_project(out / "project.yaml", stages=[DISCOVER, CLASSIFY])
    assert [v.split for v in project.videos] == ["test", "train", "train"]  # sorted by path
    vid = "train_Aggression_movie1_movie1"
    gt = pd.read_parquet(out / ids[vid]["keypoints_gt"])
    assert len(gt) == 8 * 2 * 9 and gt.keypoint.unique().tolist() == KP
    r = gt[(gt.frame == 3) & (gt.agent == 1) & (gt.keypoint == "body")].iloc[0]
    assert (r.x, r.y) == pytest.approx((d1[0, 3, 0], d1[0, 3, 1]), rel=1e-6)
    labels = pd.read_parquet(out / ids[vid]["labels"])
    assert labels[labels.frame == 1].behavior.tolist() == ["lunge", "tussle"]
    assert labels[labels.frame == 2].behavior.tolist() == ["lunge", "wing threat"]
    assert set(labels.behavior) == set(BEHS)


def test_split_and_video_problems(tmp_path):
    root = tmp_path / "fvf"
    _write_movie(root / "movie1", "movie1", 5, 0)
    with pytest.raises(FormatError, match=r"movie1_track\.mat: no train/test folder"):
        import_flyvsfly(root, tmp_path / "p")
    assert (
        yaml.safe_load(import_flyvsfly(root, tmp_path / "p", split="test").read_text())["videos"][
            0
        ]["split"]
        == "test"
    )
    (root / "movie1" / "movie1.avi").unlink()
    with pytest.raises(
        FormatError, match=r"1 Fly vs\. Fly movie.*movie1_track\.mat.*--skip-missing-videos"
    ):
        import_flyvsfly(root, tmp_path / "q", split="train")
    assert (
        main(
            [
                "import",
                "flyvsfly",
                str(root),
                "--out",
                str(tmp_path / "q"),
                "--split",
                "train",
                "--skip-missing-videos",
            ]
        )
        == 1
    )  # skipped all: nothing left to import


@pytest.mark.parametrize("v73", [False, True])
def test_mat_files_without_expected_fields(tmp_path, v73):
    save = (lambda p, d: write_mat73(p, d)) if v73 else scipy.io.savemat
    save(tmp_path / "a_track.mat", {"track": {"names": cell(NAMES)}})
    with pytest.raises(FormatError, match=r"a_track\.mat: missing variable 'trk'"):
        read_track(tmp_path / "a_track.mat")
    save(tmp_path / "b_track.mat", {"trk": {"names": cell(NAMES)}})
    with pytest.raises(FormatError, match=r"b_track\.mat: missing field 'trk\.data'"):
        read_track(tmp_path / "b_track.mat")
    save(tmp_path / "c_track.mat", {"trk": {"names": cell(NAMES[:5]), "data": np.zeros((2, 4, 7))}})
    with pytest.raises(FormatError, match=r"c_track\.mat: trk\.data has shape"):
        read_track(tmp_path / "c_track.mat")
    save(tmp_path / "d_actions.mat", {"behs": cell(BEHS)})
    with pytest.raises(FormatError, match=r"d_actions\.mat: missing variable 'bouts'"):
        read_actions(tmp_path / "d_actions.mat", 2, 10)
    bad = _bouts(10)
    bad[1, 1] = np.array([[5.0, 4.0, 0.0]])
    save(tmp_path / "e_actions.mat", {"behs": cell(BEHS), "bouts": bad})
    with pytest.raises(FormatError, match=r"bouts\{2,2\} \('wing threat'\) has bout \[5, 4\]"):
        read_actions(tmp_path / "e_actions.mat", 2, 10)
    (tmp_path / "f_track.mat").write_bytes(b"MATLAB 5.0 MAT-file" + b"\0" * 10)
    with pytest.raises(FormatError, match=r"f_track\.mat"):
        read_track(tmp_path / "f_track.mat")
