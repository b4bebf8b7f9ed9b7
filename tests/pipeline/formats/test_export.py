"""Exports of a heatmaps-contract table: DeepLabCut, SLEAP analysis HDF5, overlay video, CLI."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import yaml

from bkind.cli import main
from bkind.commands.export import export_video
from bkind.project import Runner, load_project
from pipeline.formats.dlc import write_dlc
from pipeline.formats.overlay_video import PALETTE, write_overlay
from pipeline.formats.pose import pose_from_table
from pipeline.formats.sleap import write_analysis_h5
from pipeline.stage import Artifact, Stage
from pipeline.store import read_table
from stages.heatmaps import HEATMAPS_SCHEMA
from tests.pipeline.formats.conftest import write_frame_folder


def heatmaps_table(video_id="v1", n_frames=5, n_agents=2, n_kp=3, size=(64, 48), seed=0):
    """A heatmaps-contract table; agent 2 is absent (NaN rows) in frame 1."""
    rng = np.random.default_rng(seed)
    f, a, k = np.meshgrid(
        np.arange(n_frames), np.arange(1, n_agents + 1), np.arange(n_kp), indexing="ij"
    )
    n = f.size
    x = rng.uniform(4, size[0] - 4, n)
    y = rng.uniform(4, size[1] - 4, n)
    conf = rng.uniform(0.1, 1, n)
    absent = (f.ravel() == 1) & (a.ravel() == 2)
    x[absent] = y[absent] = conf[absent] = np.nan
    df = pd.DataFrame(
        {
            "video_id": video_id,
            "frame": f.ravel(),
            "agent": a.ravel(),
            "keypoint": k.ravel(),
            "x": x,
            "y": y,
            "confidence": conf,
            "var_x": 1.0,
            "var_y": 1.0,
            "cov_xy": 0.0,
            "flags": np.where(absent, 1, 0),
        }
    )
    return pa.Table.from_pandas(df, preserve_index=False).cast(HEATMAPS_SCHEMA)


def _lookup(df, frame, agent, kp, col):
    return df[(df.frame == frame) & (df.agent == agent) & (df.keypoint == kp)][col].iloc[0]


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_dlc_export_equals_table(tmp_path, suffix):
    if suffix == ".h5":
        pytest.importorskip("tables")
    table = heatmaps_table()
    path = write_dlc(tmp_path / f"v1.dlc{suffix}", pose_from_table(table))
    df = (
        pd.read_csv(path, header=[0, 1, 2, 3], index_col=0)
        if suffix == ".csv"
        else pd.read_hdf(path)
    )
    src = table.to_pandas()
    assert df.shape == (5, 2 * 3 * 3)
    assert list(df.columns.names) == ["scorer", "individuals", "bodyparts", "coords"]
    for (scorer, ind, bp, coord), values in df.items():
        agent, kp = int(ind.removeprefix("agent")), int(bp.removeprefix("kp"))
        col = {"x": "x", "y": "y", "likelihood": "confidence"}[coord]
        expect = [_lookup(src, fr, agent, kp, col) for fr in range(5)]
        np.testing.assert_allclose(values.to_numpy(), expect, rtol=1e-6)
        assert scorer == "bkind-multi"


def test_sleap_export_equals_table(tmp_path):
    table = heatmaps_table()
    path = write_analysis_h5(
        tmp_path / "v1.analysis.h5", pose_from_table(table), video_path="v.mp4"
    )
    src = table.to_pandas()
    with h5py.File(path) as f:
        tracks, occ, scores = f["tracks"][:], f["track_occupancy"][:], f["point_scores"][:]
        assert [t.decode() for t in f["track_names"][:]] == ["agent1", "agent2"]
        assert [n.decode() for n in f["node_names"][:]] == ["kp0", "kp1", "kp2"]
    assert tracks.shape == (2, 2, 3, 5) and occ.shape == (5, 2) and scores.shape == (2, 3, 5)
    for row in src.itertuples():
        t, k, fr = row.agent - 1, row.keypoint, row.frame
        np.testing.assert_allclose(tracks[t, :, k, fr], [row.x, row.y], rtol=1e-6)
        np.testing.assert_allclose(scores[t, k, fr], row.confidence, rtol=1e-6)
    assert occ[1].tolist() == [1, 0] and occ.sum() == 9


def test_sleap_export_reads_in_sleap_io(tmp_path):
    sio = pytest.importorskip("sleap_io")
    table = heatmaps_table()
    path = write_analysis_h5(
        tmp_path / "v1.analysis.h5", pose_from_table(table), video_path="v.mp4"
    )
    labels = sio.load_analysis_h5(str(path))
    arr = labels.numpy(return_confidence=True)
    src = table.to_pandas()
    assert arr[2, 1, 0, 0] == pytest.approx(_lookup(src, 2, 2, 0, "x"), rel=1e-6)
    assert arr[2, 1, 0, 2] == pytest.approx(_lookup(src, 2, 2, 0, "confidence"), rel=1e-6)
    assert np.isnan(arr[1, 1]).all()


def test_overlay_video_draws_each_agent_in_its_colour(tmp_path):
    from pipeline.video import iter_frames, probe

    frames = write_frame_folder(tmp_path / "frames", 5)
    xy = np.full((5, 2, 1, 2), np.nan)
    xy[:, 0, 0] = (16, 24)
    xy[:, 1, 0] = (48, 24)
    xy[3, 1] = np.nan  # agent 2 absent in frame 3: nothing drawn there
    from pipeline.formats.pose import Pose

    out = write_overlay(
        frames, Pose(xy, ["kp0"], ["agent1", "agent2"]), tmp_path / "o.mp4", radius=5
    )
    info = probe(out)
    assert (info.n_frames, info.width, info.height) == (5, 64, 48)
    for i, img in iter_frames(out):
        a1, a2 = img[24, 16].astype(int), img[24, 48].astype(int)
        assert np.abs(a1 - PALETTE[0]).max() < 40  # blue dot on agent 1 (codec tolerance)
        if i == 3:
            assert np.abs(a2 - 128).max() < 20  # plain grey background
        else:
            assert np.abs(a2 - PALETTE[1]).max() < 40
    assert not list(tmp_path.glob(".o.mp4*")), "no temporary files left behind"


# ---------------------------------------------------------------- through the runner


@dataclass(frozen=True)
class ToyHeatmapsConfig:
    source: str = ""


def run_toy_heatmaps(ctx):
    """Stands in for the heatmaps stage: copies a prepared contract table into place."""
    ctx.write_table("", pa.parquet.read_table(ctx.config.source))


@dataclass(frozen=True)
class ToySegmentConfig:
    major: float = 40.0


TRACKS = pa.schema(
    [
        ("video_id", pa.string()),
        ("frame", pa.int32()),
        ("agent", pa.int16()),
        ("major", pa.float32()),
    ]
)


def run_toy_segment(ctx):
    """Stands in for the segment stage: two animals of body length ``major`` in every frame."""
    n = 5
    ctx.write_table(
        "tracks",
        pd.DataFrame(
            {
                "video_id": ctx.video.id,
                "frame": np.repeat(np.arange(n), 2),
                "agent": np.tile([1, 2], n),
                "major": ctx.config.major,
            }
        ),
    )


TOY_SEGMENT = Stage(
    name="segment",
    upstream=(),
    per_video=True,
    config=ToySegmentConfig,
    artifacts=(Artifact("tracks", TRACKS),),
    run="tests.pipeline.formats.test_export:run_toy_segment",
    code=("tests.pipeline.formats.test_export",),
)
TOY_HEATMAPS = Stage(
    name="heatmaps",
    upstream=("segment",),
    per_video=True,
    config=ToyHeatmapsConfig,
    artifacts=(Artifact("", HEATMAPS_SCHEMA),),
    run="tests.pipeline.formats.test_export:run_toy_heatmaps",
    code=("tests.pipeline.formats.test_export",),
)
TOY = [TOY_SEGMENT, TOY_HEATMAPS]


def test_export_video_through_runner(tmp_path):
    import pyarrow.parquet as pq

    frames = write_frame_folder(tmp_path / "frames", 5)
    pq.write_table(heatmaps_table(), tmp_path / "hm.parquet")
    doc = {
        "workdir": "runs",
        "agents": 2,
        "videos": [{"id": "v1", "path": str(frames), "split": "test", "fps": 10}],
        "stages": {"heatmaps": {"source": str(tmp_path / "hm.parquet")}},
    }
    (tmp_path / "project.yaml").write_text(yaml.safe_dump(doc))
    project = load_project(tmp_path / "project.yaml", stages=TOY)
    from pipeline.runner import RunError

    with pytest.raises(RunError, match="no keypoints yet"):
        export_video(project, project.videos[0], "dlc-csv", tmp_path / "out", stages=TOY)
    Runner(project, TOY).run()
    out = {
        fmt: export_video(project, project.videos[0], fmt, tmp_path / "out", stages=TOY)
        for fmt in ("dlc-csv", "sleap-h5", "video")
    }
    assert sorted(p.name for p in out.values()) == [
        "v1.analysis.h5",
        "v1.dlc.csv",
        "v1.overlay.mp4",
    ]
    df = pd.read_csv(out["dlc-csv"], header=[0, 1, 2, 3], index_col=0)
    assert df.shape == (5, 18)


def test_export_cli_without_keypoints_fails_cleanly(tmp_path):
    frames = write_frame_folder(tmp_path / "frames", 2)
    doc = {
        "workdir": "runs",
        "agents": 2,
        "videos": [{"id": "v1", "path": str(frames), "split": "test"}],
    }
    (tmp_path / "project.yaml").write_text(yaml.safe_dump(doc))
    assert (
        main(
            [
                "export",
                str(tmp_path / "project.yaml"),
                "--format",
                "dlc-csv",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 1
    )


def test_pose_from_table_orders_and_rejects_bad_tables():
    from pipeline.formats.pose import FormatError

    df = heatmaps_table().to_pandas()
    pose = pose_from_table(df.sample(frac=1.0, random_state=0))  # row order does not matter
    assert pose.agent_names == ["agent1", "agent2"] and pose.keypoint_names == ["kp0", "kp1", "kp2"]
    assert pose.xy[3, 1, 2, 0] == pytest.approx(_lookup(df, 3, 2, 2, "x"))
    named = pd.DataFrame(
        {
            "frame": [0, 0],
            "agent": [1, 1],
            "keypoint": ["nose", "ear"],
            "x": [1.0, 2.0],
            "y": [3.0, 4.0],
        }
    )
    assert pose_from_table(named).keypoint_names == ["nose", "ear"]  # as they appear
    with pytest.raises(FormatError, match="repeats frame 0, agent 1, keypoint nose"):
        pose_from_table(pd.concat([named, named.iloc[:1]]))
    with pytest.raises(FormatError, match="negative frame"):
        pose_from_table(named.assign(frame=[-1, 0]))
    with pytest.raises(FormatError, match="no rows for video 'zz'"):
        pose_from_table(df, "zz")


def toy_export_project(tmp_path, table, frames=None, file_frames=5, major=40.0):
    """A project whose heatmaps table is ``table``, on a frame folder of ``file_frames``."""
    import pyarrow.parquet as pq

    folder = write_frame_folder(tmp_path / "frames", file_frames)
    pq.write_table(table, tmp_path / "hm.parquet")
    video = {"id": "v1", "path": str(folder), "split": "test", "fps": 10}
    if frames is not None:
        video["frames"] = list(frames)
    doc = {
        "workdir": "runs",
        "agents": 2,
        "videos": [video],
        "stages": {
            "segment": {"major": major},
            "heatmaps": {"source": str(tmp_path / "hm.parquet")},
        },
    }
    (tmp_path / "project.yaml").write_text(yaml.safe_dump(doc))
    project = load_project(tmp_path / "project.yaml", stages=TOY)
    Runner(project, TOY).run()
    return project


def _export(project, fmt, out):
    return export_video(project, project.videos[0], fmt, out, stages=TOY)


def test_exports_of_a_frame_range_index_the_files_own_frames(tmp_path):
    """``frames: [4, 9]`` of a 12-frame file: table frame i is file frame i + 4 in every export.

    Each file is read back with the reader its users have (pandas for DeepLabCut, h5py and
    sleap-io for SLEAP), and each point must land on its file frame.
    """
    table = heatmaps_table()
    project = toy_export_project(tmp_path, table, frames=(4, 9), file_frames=12)
    src = table.to_pandas()
    start = 4
    csv = pd.read_csv(_export(project, "dlc-csv", tmp_path / "o"), header=[0, 1, 2, 3], index_col=0)
    dlc = [csv]
    if importlib.util.find_spec("tables"):
        dlc.append(pd.read_hdf(_export(project, "dlc-h5", tmp_path / "o")))
    for df in dlc:
        assert df.shape[0] == start + 5 and df.iloc[:start].isna().all().all()
        for r in src.itertuples():
            for coord in ("x", "y"):
                value = df.loc[
                    r.frame + start, ("bkind-multi", f"agent{r.agent}", f"kp{r.keypoint}", coord)
                ]
                np.testing.assert_allclose(value, getattr(r, coord), rtol=1e-6)
    path = _export(project, "sleap-h5", tmp_path / "o")
    with h5py.File(path) as f:
        tracks, occupancy = f["tracks"][:], f["track_occupancy"][:]
        assert f["video_path"][()].decode() == str(project.videos[0].path)
    assert tracks.shape[-1] == start + 5 and not occupancy[:start].any()
    for r in src.itertuples():
        np.testing.assert_allclose(
            tracks[r.agent - 1, :, r.keypoint, r.frame + start], [r.x, r.y], rtol=1e-6
        )
    if importlib.util.find_spec("sleap_io"):
        import sleap_io as sio

        arr = sio.load_analysis_h5(str(path)).numpy()
        for r in src.itertuples():
            np.testing.assert_allclose(
                arr[r.frame + start, r.agent - 1, r.keypoint], [r.x, r.y], rtol=1e-6
            )


def filter_by_confidence(xy, confidence, threshold=0.6):
    """movement's ``filter_by_confidence`` (movement needs Python >= 3.12, so emulated here):
    ``data.where(confidence >= threshold)``, i.e. below the threshold (or NaN) -> NaN."""
    return np.where((confidence >= threshold)[..., None], xy, np.nan)


def test_exported_likelihood_keeps_the_confident_points_at_the_ecosystems_threshold(tmp_path):
    """Sharp heatmaps pass movement's / DeepLabCut's 0.6 threshold, diffuse ones do not.

    The raw softmax peak (``confidence``, 0.11 here as in the demo) stays in our own table;
    as the exported likelihood it would have dropped every point.
    """
    body = 40.0
    df = heatmaps_table(n_frames=6).to_pandas()
    sharp = (df.keypoint != 2).to_numpy()  # kp0, kp1: sharp; kp2: diffuse
    sigma = np.where(sharp, 0.03 * body, 0.2 * body)  # px; the tolerance is 0.1 * body
    present = df.x.notna().to_numpy()
    df["confidence"] = np.where(present, 0.11, np.nan)
    df["var_x"] = np.where(present, sigma**2, np.nan)
    df["var_y"] = np.where(present, (0.5 * sigma) ** 2, np.nan)
    df["cov_xy"] = np.where(present, 0.0, np.nan)
    table = pa.Table.from_pandas(df, preserve_index=False).cast(HEATMAPS_SCHEMA)
    project = toy_export_project(tmp_path, table, major=body)
    confident = np.zeros((6, 2, 3), bool)
    confident[:, :, :2] = True
    confident[1, 1] = False  # agent 2 is absent in frame 1

    csv = pd.read_csv(_export(project, "dlc-csv", tmp_path / "o"), header=[0, 1, 2, 3], index_col=0)
    xy = csv.xs("x", level="coords", axis=1).to_numpy().reshape(6, 2, 3)
    xy = np.stack([xy, csv.xs("y", level="coords", axis=1).to_numpy().reshape(6, 2, 3)], -1)
    likelihood = csv.xs("likelihood", level="coords", axis=1).to_numpy().reshape(6, 2, 3)
    assert np.nanmin(likelihood) >= 0 and np.nanmax(likelihood) <= 1
    kept = np.isfinite(filter_by_confidence(xy, likelihood)).all(-1)
    np.testing.assert_array_equal(kept, confident)

    with h5py.File(_export(project, "sleap-h5", tmp_path / "o")) as f:
        scores = f["point_scores"][:].transpose(2, 0, 1)  # (frames, tracks, nodes)
        tracks = f["tracks"][:].transpose(3, 0, 2, 1)
    np.testing.assert_array_equal(
        np.isfinite(filter_by_confidence(tracks, scores)).all(-1), confident
    )
    raw = read_table(project.workdir / "heatmaps" / "v1.parquet").column("confidence")
    assert np.nanmax(raw.to_numpy(zero_copy_only=False)) == pytest.approx(0.11)


def test_export_likelihood_is_the_mass_within_a_tenth_of_a_body_length():
    from pipeline.formats.pose import export_likelihood

    # isotropic: exactly the Gaussian's mass within r = 0.1 * 50 = 5 px
    assert export_likelihood(4.0, 4.0, 0.0, 50.0) == pytest.approx(1 - np.exp(-25 / 8))
    # anisotropic: the widest axis (eigenvalue 5 of [[4, 1], [1, 4]]) counts, a lower bound
    assert export_likelihood(4.0, 4.0, 1.0, 50.0) == pytest.approx(1 - np.exp(-25 / 10))
    assert export_likelihood(0.0, 0.0, 0.0, 50.0) == 1.0
    assert np.isnan(export_likelihood(np.nan, np.nan, np.nan, 50.0))
    # the threshold 0.6 sits at a spread of 0.739 times the tolerance
    r = 5.0
    assert export_likelihood((0.738 * r) ** 2, 0.0, 0.0, 50.0) > 0.6
    assert export_likelihood((0.740 * r) ** 2, 0.0, 0.0, 50.0) < 0.6
    with pytest.raises(ValueError, match="body length"):
        export_likelihood(1.0, 1.0, 0.0, 0.0)
