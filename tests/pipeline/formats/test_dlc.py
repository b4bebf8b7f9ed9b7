"""DeepLabCut .csv/.h5 reading (multi- and single-animal, labelled data), writing, import."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml

from bkind.cli import main
from pipeline.formats.dlc import pose_to_frame, read_dlc, write_dlc
from pipeline.formats.pose import FormatError, Pose

SCORER = "DLC_dlcrnetms5_miceMay1shuffle1_200000"


def _ma_csv(
    path, rows, individuals=("mouse1", "mouse2"), bodyparts=("snout", "tailbase"), single=()
):
    """A multi-animal csv exactly as DeepLabCut writes it (4 header rows, frame index)."""
    cols = [(i, b) for i in individuals for b in bodyparts] + [("single", b) for b in single]
    lines = [
        ",".join(["scorer"] + [SCORER] * 3 * len(cols)),
        ",".join(["individuals"] + [i for i, _ in cols for _ in range(3)]),
        ",".join(["bodyparts"] + [b for _, b in cols for _ in range(3)]),
        ",".join(["coords"] + ["x", "y", "likelihood"] * len(cols)),
    ]
    for f, values in rows:
        lines.append(",".join([str(f)] + ["" if np.isnan(v) else repr(float(v)) for v in values]))
    path.write_text("\n".join(lines) + "\n")
    return path


def _values(n_frames, n_cols, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 100, (n_frames, n_cols, 3))
    v[..., 2] = rng.uniform(0, 1, (n_frames, n_cols))
    return v


def test_multi_animal_csv(tmp_path):
    v = _values(4, 5)
    v[2, 1, :] = np.nan  # mouse1 tailbase missing in frame 2
    path = _ma_csv(tmp_path / "m.csv", [(f, v[f].ravel()) for f in range(4)], single=("cage",))
    pose = read_dlc(path)
    assert pose.agent_names == ["mouse1", "mouse2"]  # the 'single' individual is not an animal
    assert pose.keypoint_names == ["snout", "tailbase"]
    assert pose.xy.shape == (4, 2, 2, 2)
    np.testing.assert_allclose(pose.xy[:, 1, 0], v[:, 2, :2])  # mouse2 snout
    np.testing.assert_allclose(pose.scores[:, 0, 1][[0, 1, 3]], v[[0, 1, 3], 1, 2])
    assert np.isnan(pose.xy[2, 0, 1]).all()


def test_single_animal_csv_and_labelled_data_index(tmp_path):
    lines = [
        f"scorer,{SCORER},{SCORER},{SCORER}",
        "bodyparts,nose,nose,nose",
        "coords,x,y,likelihood",
        "labeled-data/clip/img0007.png,10.5,20.5,1.0",
        "labeled-data/clip/img0003.png,11.5,21.5,1.0",
    ]
    path = tmp_path / "CollectedData_me.csv"
    path.write_text("\n".join(lines) + "\n")
    pose = read_dlc(path)
    assert pose.agent_names == ["animal"]
    assert pose.frames.tolist() == [3, 7]
    np.testing.assert_allclose(pose.xy[:, 0, 0], [[11.5, 21.5], [10.5, 20.5]])


def test_bad_csv_names_the_file(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(FormatError, match=r"x\.csv.*header rows"):
        read_dlc(path)
    with pytest.raises(FormatError, match="does not exist"):
        read_dlc(tmp_path / "nope.csv")


def test_multi_animal_h5_as_deeplabcut_saves_it(tmp_path):
    pytest.importorskip("tables")
    v = _values(3, 4)
    cols = pd.MultiIndex.from_product(
        [[SCORER], ["m1", "m2"], ["snout", "tailbase"], ["x", "y", "likelihood"]],
        names=["scorer", "individuals", "bodyparts", "coords"],
    )
    df = pd.DataFrame(v.reshape(3, -1), columns=cols)
    df.to_hdf(tmp_path / "m.h5", key="df_with_missing", format="table", mode="w")
    pose = read_dlc(tmp_path / "m.h5")
    assert pose.agent_names == ["m1", "m2"]
    np.testing.assert_allclose(pose.xy[:, 1, 1], v[:, 3, :2])


def _pose(n=6):
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 50, (n, 2, 3, 2))
    xy[1, 1] = np.nan
    return Pose(
        xy, ["kp0", "kp1", "kp2"], ["agent1", "agent2"], scores=rng.uniform(0, 1, (n, 2, 3))
    )


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_write_read_round_trip(tmp_path, suffix):
    if suffix == ".h5":
        pytest.importorskip("tables")
    pose = _pose()
    path = write_dlc(tmp_path / f"out{suffix}", pose)
    df = (
        pd.read_csv(path, header=[0, 1, 2, 3], index_col=0)
        if suffix == ".csv"
        else pd.read_hdf(path)
    )
    assert list(df.columns.names) == ["scorer", "individuals", "bodyparts", "coords"]
    assert df.index.tolist() == list(range(6))
    np.testing.assert_allclose(df[("bkind-multi", "agent2", "kp1", "x")], pose.xy[:, 1, 1, 0])
    np.testing.assert_allclose(
        df[("bkind-multi", "agent1", "kp2", "likelihood")], pose.scores[:, 0, 2]
    )
    back = read_dlc(path)
    np.testing.assert_allclose(back.xy, pose.xy)
    assert back.keypoint_names == pose.keypoint_names


def test_pose_to_frame_spreads_sparse_frames():
    pose = Pose(np.ones((2, 1, 1, 2)), ["a"], ["x"], frames=np.array([1, 3]))
    df = pose_to_frame(pose)
    assert df.index.tolist() == [0, 1, 2, 3]
    assert df.iloc[0].isna().all() and df.iloc[1, 0] == 1.0


def test_exported_dlc_reads_in_movement(tmp_path):
    load_poses = pytest.importorskip("movement.io.load_poses")
    path = write_dlc(tmp_path / "out.csv", _pose())
    ds = load_poses.from_dlc_file(path)
    assert list(ds.individuals.values) == ["agent1", "agent2"]


def test_import_dlc_project(tmp_path, mp4):
    v = _values(5, 4)
    src = _ma_csv(tmp_path / "clipDLC.csv", [(f, v[f].ravel()) for f in range(5)])
    out = tmp_path / "proj"
    assert (
        main(["import", "dlc", str(src), "--video", str(mp4), "--out", str(out), "--id", "c1"]) == 0
    )
    doc = yaml.safe_load((out / "project.yaml").read_text())
    assert (
        doc["agents"] == 2
        and doc["videos"][0]["id"] == "c1"
        and doc["videos"][0]["split"] == "train"
    )
    gt = pd.read_parquet(out / "gt" / "c1.keypoints.parquet")
    assert len(gt) == 5 * 2 * 2
    row = gt[(gt.frame == 4) & (gt.agent == 2) & (gt.keypoint == "tailbase")].iloc[0]
    assert (row.x, row.y) == pytest.approx(tuple(v[4, 3, :2]), abs=1e-4)
    assert (
        main(["import", "dlc", str(src), "--video", str(mp4), "--out", str(out), "--agents", "2"])
        == 2
    )


def test_exported_dlc_header_parses_in_sleap_io(tmp_path):
    # sleap-io reads DeepLabCut *training* tables (image-path rows), not per-frame outputs, so
    # this checks the individuals and body parts it finds in our header, not the coordinates.
    sio = pytest.importorskip("sleap_io")
    labels = sio.load_dlc(str(write_dlc(tmp_path / "out.csv", _pose())))
    assert [t.name for t in labels.tracks] == ["agent1", "agent2"]
    assert labels.skeletons[0].node_names == ["kp0", "kp1", "kp2"]


@pytest.mark.parametrize("individuals", [("mouse1", "mouse2"), None])
def test_collected_data_csv_with_three_index_columns(tmp_path, individuals):
    """DeepLabCut >= 2.2 labelled data: index columns labeled-data, video, image name."""
    bodyparts = ("snout", "tailbase")
    cols = [(i, b) for i in (individuals or ("",)) for b in bodyparts]
    head = [
        ["scorer", "", ""] + ["John"] * 2 * len(cols),
        *([["individuals", "", ""] + [i for i, _ in cols for _ in "xy"]] if individuals else []),
        ["bodyparts", "", ""] + [b for _, b in cols for _ in "xy"],
        ["coords", "", ""] + ["x", "y"] * len(cols),
    ]
    values = np.arange(2 * 2 * len(cols), dtype=float).reshape(2, -1) + 0.5
    values[1, 0] = np.nan  # a point the labeller skipped
    body = [
        ["labeled-data", "clip1", name, *("" if np.isnan(v) else repr(float(v)) for v in row)]
        for name, row in zip(("img0010.png", "img0003.png"), values, strict=True)
    ]
    path = tmp_path / "CollectedData_John.csv"
    path.write_text("\n".join(",".join(r) for r in head + body) + "\n")
    pose = read_dlc(path)
    assert pose.frames.tolist() == [3, 10]
    assert pose.keypoint_names == list(bodyparts)
    assert pose.agent_names == (list(individuals) if individuals else ["animal"])
    np.testing.assert_allclose(pose.xy[1].reshape(-1), values[0])  # frame 10
    assert np.isnan(pose.xy[0, 0, 0, 0]) and pose.xy[0, 0, 0, 1] == values[1, 1]


def test_dlc_h5_needs_nothing_beyond_the_readme_install(tmp_path, monkeypatch, capsys):
    """The README installs ``pip install -e .``; its first export example is ``dlc-h5``."""
    import re
    import sys
    import tomllib
    from pathlib import Path

    from pipeline.errors import MissingDependencyError
    from pipeline.formats.dlc import TABLES_MISSING

    root = Path(__file__).resolve().parents[3]
    deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(re.match(r"tables\b", d) for d in deps), deps
    assert "pip install -e ." in (root / "README.md").read_text()
    # A broken installation without PyTables says how to repair it, with the README's words.
    assert "pip install tables" in TABLES_MISSING and "[dlc]" not in TABLES_MISSING
    monkeypatch.setitem(sys.modules, "tables", None)  # import tables -> ImportError
    pose = Pose(np.zeros((2, 1, 1, 2)), ["nose"], ["mouse1"])
    with pytest.raises(MissingDependencyError, match="PyTables"):
        write_dlc(tmp_path / "x.h5", pose)
