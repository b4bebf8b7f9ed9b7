"""SLEAP analysis HDF5 and .slp reading, track selection, analysis export, `bkind import sleap`."""

from __future__ import annotations

import h5py
import numpy as np
import pandas as pd
import pytest
import yaml

from bkind.cli import main
from pipeline.formats.pose import FormatError, Pose
from pipeline.formats.sleap import (
    import_sleap,
    read_analysis_h5,
    read_sleap,
    select_tracks,
    write_analysis_h5,
)
from tests.pipeline.formats.conftest import write_sleap_analysis, write_slp

NODES = ["head", "thorax", "abdomen", "wingL"]


def _xy(n_frames=7, n_tracks=2, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 60, (n_frames, n_tracks, len(NODES), 2))
    xy[3, 1] = np.nan  # track 1 absent in frame 3
    xy[4, 0, 2] = np.nan  # one missing node
    return xy


def test_analysis_h5_in_sleap_layout_reads_back(tmp_path):
    xy = _xy()
    scores = np.random.default_rng(1).uniform(0.2, 1, xy.shape[:3])
    path = write_sleap_analysis(
        tmp_path / "a.analysis.h5", xy, NODES, ["track_0", "track_1"], scores
    )
    with h5py.File(path) as f:  # the fixture really is in SLEAP's transposed layout
        assert f["tracks"].shape == (2, 2, len(NODES), 7)
        assert f["track_occupancy"].shape == (7, 2)
    pose = read_analysis_h5(path)
    assert pose.keypoint_names == NODES
    assert pose.agent_names == ["track_0", "track_1"]
    np.testing.assert_allclose(pose.xy, xy)
    np.testing.assert_allclose(pose.scores, scores)
    assert pose.frames.tolist() == list(range(7))


def test_analysis_h5_errors_name_file_and_dataset(tmp_path):
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("tracks", data=np.zeros((2, 2, 3, 5)))
    with pytest.raises(FormatError, match=r"bad\.h5.*'node_names'"):
        read_analysis_h5(path)
    with h5py.File(path, "a") as f:
        f.create_dataset("node_names", data=[b"a", b"b"])  # 2 names for 3 nodes
    with pytest.raises(FormatError, match="node_names"):
        read_analysis_h5(path)
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    with pytest.raises(FormatError, match="not an HDF5"):
        read_sleap(text)


def test_slp_node_order_tracks_and_fragments(tmp_path):
    pytest.importorskip("sleap_io")
    rng = np.random.default_rng(2)
    stored = ["thorax", "head", "abdomen", "wingL"]  # metadata node list order
    order = [1, 0, 2, 3]  # the skeleton's order: head, thorax, abdomen, wingL
    frames = []
    truth = np.full((6, 2, 4, 2), np.nan)
    for f in range(6):
        fr = []
        for t in range(2):
            pts = rng.uniform(0, 80, (4, 2))
            truth[f, t] = pts
            fr.append((t, pts, np.full(4, 0.9)))
        if f == 4:  # a fragment track: an extra detection in one frame
            fr.append((2, rng.uniform(0, 80, (4, 2)), np.full(4, 0.3)))
        frames.append(fr)
    path = write_slp(tmp_path / "p.slp", stored, order, frames)
    pose = read_sleap(path)
    assert pose.keypoint_names == NODES
    assert pose.n_agents == 3
    kept = select_tracks(pose, None, "p.slp")
    assert kept.agent_names == ["1", "2"]
    np.testing.assert_allclose(kept.xy, truth)
    np.testing.assert_allclose(kept.scores, 0.9)
    with pytest.raises(FormatError, match="3 agents asked for"):
        select_tracks(kept, 3, "p.slp")


def test_select_tracks_keeps_most_occupied_in_file_order():
    xy = np.full((10, 3, 1, 2), np.nan)
    xy[:2, 0] = 1.0  # fragment
    xy[:, 1] = 2.0
    xy[1:, 2] = 3.0
    pose = Pose(xy, ["c"], ["a", "b", "c"])
    assert select_tracks(pose).agent_names == ["b", "c"]
    assert select_tracks(pose, 1).agent_names == ["b"]
    assert select_tracks(pose, 3).agent_names == ["a", "b", "c"]


def test_import_sleap_project(tmp_path, mp4):
    xy = _xy()
    src = write_sleap_analysis(tmp_path / "clip.analysis.h5", xy, NODES, ["track_0", "track_1"])
    out = tmp_path / "proj"
    assert (
        main(
            ["import", "sleap", str(src), "--video", str(mp4), "--out", str(out), "--split", "test"]
        )
        == 0
    )
    doc = yaml.safe_load((out / "project.yaml").read_text())
    assert doc["agents"] == 2
    assert doc["videos"] == [
        {
            "id": "clip",
            "path": str(mp4),
            "split": "test",
            "keypoints_gt": "gt/clip.keypoints.parquet",
        }
    ]
    gt = pd.read_parquet(out / "gt" / "clip.keypoints.parquet")
    assert len(gt) == 7 * 2 * len(NODES)
    assert list(gt.columns) == ["video_id", "frame", "agent", "keypoint", "x", "y", "visible"]
    assert gt["keypoint"].unique().tolist() == NODES
    assert sorted(gt["agent"].unique()) == [1, 2]
    row = gt[(gt.frame == 2) & (gt.agent == 2) & (gt.keypoint == "abdomen")].iloc[0]
    assert row.x == pytest.approx(xy[2, 1, 2, 0], abs=1e-4)
    assert row.y == pytest.approx(xy[2, 1, 2, 1], abs=1e-4)
    absent = gt[(gt.frame == 3) & (gt.agent == 2)]
    assert not absent.visible.any() and absent.x.isna().all()
    assert gt.visible.sum() == np.isfinite(xy).all(-1).sum()
    # a second video merges into the same project, and a bad id is refused
    src2 = write_sleap_analysis(tmp_path / "b.h5", _xy(seed=3), NODES, ["a", "b"])
    import_sleap(src2, mp4, out, video_id="clip2")
    assert [v["id"] for v in yaml.safe_load((out / "project.yaml").read_text())["videos"]] == [
        "clip",
        "clip2",
    ]
    with pytest.raises(FormatError, match="not safe"):
        import_sleap(src2, mp4, out, video_id="../x")
    assert main(["import", "sleap", str(src), "--out", str(out)]) == 2  # --video missing


def test_import_sleap_with_a_test_fraction_cuts_frame_ranges(tmp_path, mp4):
    from bkind.project import load_project
    from pipeline.video import iter_frames, probe

    n = probe(mp4).n_frames
    xy = _xy(n_frames=n)
    src = write_sleap_analysis(tmp_path / "clip.analysis.h5", xy, NODES, ["track_0", "track_1"])
    out = tmp_path / "proj"
    argv = ["import", "sleap", str(src), "--video", str(mp4), "--out", str(out)]
    assert main([*argv, "--test-fraction", "0.25"]) == 0
    cut = round(0.75 * n)
    videos = yaml.safe_load((out / "project.yaml").read_text())["videos"]
    assert [(v["id"], v["split"], v["frames"]) for v in videos] == [
        ("clip_train", "train", [0, cut]),
        ("clip_test", "test", [cut, n]),
    ]
    test = load_project(out / "project.yaml").video("clip_test")
    assert probe(test.source).n_frames == n - cut
    assert sum(1 for _ in iter_frames(test.source)) == n - cut
    gt = pd.read_parquet(out / "gt" / "clip_test.keypoints.parquet")
    assert sorted(gt.frame.unique()) == list(range(n - cut))  # renumbered from the cut
    row = gt[(gt.frame == 0) & (gt.agent == 1) & (gt.keypoint == "head")].iloc[0]
    assert row.x == pytest.approx(xy[cut, 0, 0, 0], abs=1e-4)
    assert main([*argv, "--test-fraction", "1.5"]) == 1
    assert main([*argv, "--test-fraction", "0.2", "--split", "test"]) == 2


def test_write_analysis_h5_matches_sleap_layout(tmp_path):
    xy = _xy(n_frames=5)
    scores = np.random.default_rng(4).uniform(0, 1, xy.shape[:3])
    pose = Pose(xy, NODES, ["agent1", "agent2"], scores=scores)
    path = write_analysis_h5(tmp_path / "out.analysis.h5", pose, video_path="v.mp4")
    with h5py.File(path) as f:
        assert f["tracks"].shape == (2, 2, len(NODES), 5)
        assert f["track_occupancy"].shape == (5, 2)
        assert f["point_scores"].shape == (2, len(NODES), 5)
        assert f["instance_scores"].shape == (2, 5)
        assert [n.decode() for n in f["node_names"][:]] == NODES
        assert [n.decode() for n in f["track_names"][:]] == ["agent1", "agent2"]
        np.testing.assert_array_equal(f["tracks"][:].transpose(3, 0, 2, 1), xy)
        assert f["track_occupancy"][3].tolist() == [1, 0]
        assert f["video_path"][()].decode() == "v.mp4"
    back = read_analysis_h5(path)
    np.testing.assert_allclose(back.xy, xy)
    np.testing.assert_allclose(
        back.scores[np.isfinite(xy).all(-1)], scores[np.isfinite(xy).all(-1)]
    )


def test_written_analysis_h5_reads_in_sleap_io(tmp_path):
    sio = pytest.importorskip("sleap_io")
    xy = _xy(n_frames=5)
    pose = Pose(xy, NODES, ["agent1", "agent2"], scores=np.full(xy.shape[:3], 0.7))
    path = write_analysis_h5(tmp_path / "out.analysis.h5", pose, video_path="v.mp4")
    labels = sio.load_analysis_h5(str(path))
    assert labels.skeletons[0].node_names == NODES
    assert [t.name for t in labels.tracks] == ["agent1", "agent2"]
    arr = labels.numpy()
    np.testing.assert_allclose(arr[:5], xy.astype(np.float32), rtol=1e-6)


def test_slp_untracked_instances(tmp_path):
    pytest.importorskip("sleap_io")
    rng = np.random.default_rng(6)
    one = [[(-1, rng.uniform(0, 9, (4, 2)), np.full(4, 0.5))] for _ in range(3)]
    pose = read_sleap(write_slp(tmp_path / "one.slp", NODES, [0, 1, 2, 3], one))
    assert pose.n_agents == 1 and pose.n_frames == 3  # a single untracked animal is fine
    two = [fr + [(-1, rng.uniform(0, 9, (4, 2)), np.full(4, 0.5))] for fr in one]
    with pytest.raises(FormatError, match="no tracks.*up to 2 animals"):
        read_sleap(write_slp(tmp_path / "two.slp", NODES, [0, 1, 2, 3], two))
