"""Tests of the ``features`` stage: the numbers (on known trajectories) and the stage itself."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from bkind.project import load_project
from pipeline.config import stage_config
from pipeline.keypoints_gt import KeypointsGTError
from pipeline.masks import MASKS_SCHEMA, encode_label_map
from pipeline.stage import Artifact, Stage, StageContext
from pipeline.store import ArtifactError, conform, read_table, write_table
from stages.features import STAGE as FEATURES
from stages.features import FeaturesConfig
from stages.features.compute import (
    KeypointSeries,
    TrackSeries,
    apply_gaps,
    body_axis,
    compute_features,
    plan_gaps,
    smooth,
)
from stages.features.run import run
from stages.heatmaps import STAGE as HEATMAPS

FPS = 30.0

try:  # the real segment declaration once it exists; its contract otherwise
    from stages.segment import STAGE as SEGMENT
except ImportError:
    TRACKS_SCHEMA = pa.schema(
        [
            ("video_id", pa.string()),
            ("frame", pa.int32()),
            ("agent", pa.int16()),
            ("area", pa.int32()),
        ]
        + [(c, pa.int32()) for c in ("x0", "y0", "x1", "y1")]
        + [(c, pa.float32()) for c in ("cx", "cy", "angle", "major", "minor", "score")]
        + [("flags", pa.int32())]
    )
    SEGMENT = Stage(
        "segment",
        (),
        True,
        FeaturesConfig,
        (Artifact("masks", MASKS_SCHEMA), Artifact("tracks", TRACKS_SCHEMA)),
        run="stages.segment:run",
    )
TRACKS_SCHEMA = SEGMENT.artifact("tracks").schema
DISCOVER = Stage("discover", (), False, FeaturesConfig, (), run="stages.discover:run")
STAGES = [SEGMENT, DISCOVER, HEATMAPS, FEATURES]


def series(x, y, **kw):
    return KeypointSeries(np.asarray(x, float), np.asarray(y, float), **kw)


# ---------------------------------------------------------------- numbers


def test_speed_and_acceleration_of_a_known_trajectory():
    t = np.arange(60) / FPS
    vx, vy, ax, ay = 40.0, -25.0, 90.0, 30.0  # px/s and px/s^2
    x = 100 + vx * t + 0.5 * ax * t**2
    y = 200 + vy * t + 0.5 * ay * t**2
    kp = series(x[:, None, None], y[:, None, None])
    f = compute_features(kp, FPS, FeaturesConfig())
    np.testing.assert_allclose(f["a1_kp00_speed"], np.hypot(vx + ax * t, vy + ay * t), rtol=1e-5)
    np.testing.assert_allclose(f["a1_kp00_accel"], np.hypot(ax, ay), rtol=1e-4)
    # Uniform circular motion: speed r*w, centripetal acceleration r*w^2.
    r, w = 50.0, 2 * np.pi * 0.25
    t = np.arange(300) / FPS
    kp = series((r * np.cos(w * t))[:, None, None], (r * np.sin(w * t))[:, None, None])
    f = compute_features(kp, FPS, FeaturesConfig())
    np.testing.assert_allclose(f["a1_kp00_speed"][2:-2], r * w, rtol=1e-3)
    np.testing.assert_allclose(f["a1_kp00_accel"][3:-3], r * w * w, rtol=1e-3)
    assert all(v.dtype == np.float32 and v.shape == (300,) for v in f.values())


def test_distances_angles_and_names_for_two_agents():
    # Agent 1: keypoints along +x; agent 2: keypoints along +y, 90 px to the right.
    x = np.array([[[0.0, 10.0, 20.0], [100.0, 100.0, 100.0]]])
    y = np.array([[[0.0, 0.0, 0.0], [-10.0, 0.0, 10.0]]])
    f = compute_features(series(x, y), FPS, FeaturesConfig(speed=False))
    assert f["dist_a1kp00_a1kp02"][0] == pytest.approx(20)
    assert f["dist_a1kp00_a2kp02"][0] == pytest.approx(np.hypot(100, 10))
    # Axis of agent 1 points from the centroid to keypoint 0, i.e. along -x.
    assert (f["a1_axis_cos"][0], f["a1_axis_sin"][0]) == pytest.approx((-1, 0), abs=1e-6)
    assert (f["a2_axis_cos"][0], f["a2_axis_sin"][0]) == pytest.approx((0, -1), abs=1e-6)
    assert (f["a1_kp00_kp01_cos"][0], f["a1_kp00_kp01_sin"][0]) == pytest.approx((1, 0))
    # Agent 2 is straight behind agent 1 (which faces -x); agent 2 faces -y, and agent 1 (at
    # -x) is at -90 degrees from that (angles from +x towards +y, image y pointing down).
    assert (f["a1_bearing_a2_cos"][0], f["a1_bearing_a2_sin"][0]) == pytest.approx(
        (-1, 0), abs=1e-6
    )
    assert (f["a2_bearing_a1_cos"][0], f["a2_bearing_a1_sin"][0]) == pytest.approx(
        (0, -1), abs=1e-6
    )
    # Heading of agent 2 relative to agent 1: from -x (180) to -y (-90 = 270) is +90 degrees.
    assert (f["a1_a2_heading_cos"][0], f["a1_a2_heading_sin"][0]) == pytest.approx((0, 1), abs=1e-6)
    # Agent 1's kp0->kp1 (+x) relative to the direction to agent 2 (+x): zero angle.
    assert (f["a1_kp00_kp01_rel_a2_cos"][0], f["a1_kp00_kp01_rel_a2_sin"][0]) == pytest.approx(
        (1, 0), abs=1e-6
    )
    n_pairs = 6 * 5 // 2
    assert sum(k.startswith("dist_") for k in f) == n_pairs


def test_body_axis_is_continuous_and_points_to_keypoint_0():
    # A three-point body rotating slowly through a full turn: the principal axis alone would
    # flip by 180 degrees; the oriented axis follows the keypoint-0 end throughout.
    ang = np.linspace(0, 2 * np.pi, 200)
    offs = np.array([12.0, 0.0, -8.0])  # keypoint 0 at the front
    x = 50 + np.cos(ang)[:, None] * offs
    y = 50 + np.sin(ang)[:, None] * offs
    _, _, ux, uy = body_axis(x[:, None, :], y[:, None, :])
    np.testing.assert_allclose(ux[:, 0], np.cos(ang), atol=1e-9)
    np.testing.assert_allclose(uy[:, 0], np.sin(ang), atol=1e-9)


def test_gap_interpolation_and_flags_for_an_agent_that_leaves_and_returns():
    t_len = 80
    t = np.arange(t_len, dtype=float)
    x = np.stack([np.stack([t, t + 5], -1), np.stack([200 - t, 205 - t], -1)], axis=1)
    y = np.full_like(x, 50.0)
    y[:, 1] += 30
    x[10:13, 1] = np.nan  # short gap: 3 frames
    x[30:50, 1] = np.nan  # long gap: 20 frames
    x[:4, 0] = np.nan  # agent 1 enters late: a leading gap cannot be interpolated
    y[np.isnan(x)] = np.nan
    cfg = FeaturesConfig(max_gap=5)
    f = compute_features(series(x, y), FPS, cfg)
    np.testing.assert_allclose(f["a2_kp00_x"][10:13], 200 - t[10:13], rtol=1e-6)
    interp = f["a2_interp_flag"]
    gap = f["a2_gap_flag"]
    assert set(np.flatnonzero(interp)) == {10, 11, 12}
    assert set(np.flatnonzero(gap)) == set(range(30, 50))
    assert set(np.flatnonzero(f["a1_gap_flag"])) == set(range(4))
    assert not f["a1_interp_flag"].any()
    for name in ("a2_kp00_x", "dist_a1kp00_a2kp01", "a2_axis_sin", "a1_bearing_a2_cos"):
        assert np.isnan(f[name][30:50]).all(), name
        assert np.isfinite(f[name][13:29]).all(), name
    assert np.isnan(f["dist_a1kp00_a1kp01"][:4]).all()
    # Speed is NaN only next to a long gap (central differences), finite across the short one.
    assert np.isfinite(f["a2_kp00_speed"][5:29]).all()
    assert np.isnan(f["a2_kp00_speed"][29:51]).all()
    # With max_gap 0 nothing is filled.
    f0 = compute_features(series(x, y), FPS, replace(cfg, max_gap=0))
    assert set(np.flatnonzero(f0["a2_gap_flag"])) == {10, 11, 12} | set(range(30, 50))


def test_gap_plan_on_edges_and_exact_interpolation():
    v = np.array([np.nan, 1.0, np.nan, np.nan, 4.0, np.nan])[:, None]
    plan = plan_gaps(np.isnan(v), max_gap=2)
    np.testing.assert_array_equal(apply_gaps(v, plan)[:, 0], [np.nan, 1, 2, 3, 4, np.nan])
    np.testing.assert_array_equal(plan.missing[:, 0], [True, False, False, False, False, True])


def test_smoothing_averages_and_keeps_gaps():
    rng = np.random.default_rng(0)
    v = 10 + rng.normal(0, 1, (500, 1))
    v[100:110] = np.nan
    s = smooth(v, 9)
    assert np.isnan(s[100:110]).all() and np.isfinite(s[:100]).all() and np.isfinite(s[110:]).all()
    assert np.nanstd(s) < np.nanstd(v) / 2
    np.testing.assert_allclose(s[50, 0], v[46:55, 0].mean())
    np.testing.assert_allclose(s[0, 0], v[:5, 0].mean())  # window shortened at the start
    with pytest.raises(ValueError, match="smoothing"):
        FeaturesConfig(smoothing=4).validate()


def test_mask_features_from_tracks():
    t_len = 5
    ones = np.ones((t_len, 2))
    tracks = TrackSeries(
        cx=np.stack([np.arange(t_len) * 3.0, np.full(t_len, 40.0)], 1),
        cy=np.stack([np.zeros(t_len), np.full(t_len, 30.0)], 1),
        area=ones * 100,
        angle=np.stack([np.full(t_len, np.pi / 2 - 0.01), np.full(t_len, -np.pi / 2 + 0.01)], 1),
        major=ones * 20,
        minor=ones * 5,
    )
    kp = series(np.zeros((t_len, 2, 2)), np.zeros((t_len, 2, 2)))
    f = compute_features(kp, FPS, FeaturesConfig(), tracks)
    np.testing.assert_allclose(f["mask_a1_speed"], 3 * FPS, rtol=1e-5)
    np.testing.assert_allclose(f["mask_dist_a1_a2"][0], 50.0)
    np.testing.assert_allclose(f["mask_a1_elongation"], 0.25)
    # Two ellipses almost aligned (89.4 and -89.4 degrees) differ by 1.1 degrees, not 179.
    np.testing.assert_allclose(f["mask_heading_a1_a2_cos2"], np.cos(0.04), rtol=1e-5)


def test_thousands_of_frames_are_vectorised():
    # No timing assertion (benchmarks do that); this checks the shapes on a long input.
    rng = np.random.default_rng(1)
    x = rng.normal(100, 20, (5000, 2, 10))
    f = compute_features(series(x, x[::-1]), FPS, FeaturesConfig(smoothing=5))
    assert all(len(v) == 5000 for v in f.values())
    # positions, speed + accel, distances, axes, pair directions (absolute and relative to the
    # other agent), bearings, relative heading, flags
    assert len(f) == 40 + 40 + 190 + 4 + 180 + 180 + 4 + 2 + 4


# ---------------------------------------------------------------- the stage


def _project(tmp_path, n_frames, agents=2, features=None, gt=False):
    frames = tmp_path / "videos" / "v1"
    frames.mkdir(parents=True)
    cv2.imwrite(str(frames / "000000.png"), np.zeros((8, 8, 3), np.uint8))
    video = {"id": "v1", "path": "videos/v1", "split": "train", "fps": FPS}
    if gt:
        video["keypoints_gt"] = "gt.parquet"
    data = {
        "workdir": "work",
        "agents": agents,
        "videos": [video],
        "stages": {"features": features or {}},
    }
    (tmp_path / "project.yaml").write_text(yaml.safe_dump(data))
    return tmp_path / "project.yaml"


def _write_segment(work, n_frames, tracks_rows):
    empty = encode_label_map(np.zeros((8, 8), np.uint8))
    write_table(
        work / "segment" / "v1.masks.parquet",
        pa.table(
            {
                "video_id": ["v1"] * n_frames,
                "frame": pa.array(range(n_frames), pa.int32()),
                "height": pa.array([8] * n_frames, pa.int32()),
                "width": pa.array([8] * n_frames, pa.int32()),
                "labels_png": [empty] * n_frames,
            }
        ),
        SEGMENT.artifact("masks").spec,
    )
    write_table(
        work / "segment" / "v1.tracks.parquet",
        pd.DataFrame(tracks_rows),
        SEGMENT.artifact("tracks").spec,
    )


def _tracks_rows(x, y):
    rows = []
    for t in range(x.shape[0]):
        for n in range(x.shape[1]):
            if np.isnan(x[t, n]).all():
                continue
            rows.append(
                dict(
                    video_id="v1",
                    frame=t,
                    agent=n + 1,
                    area=50,
                    x0=0,
                    y0=0,
                    x1=5,
                    y1=5,
                    cx=np.nanmean(x[t, n]),
                    cy=np.nanmean(y[t, n]),
                    angle=0.3,
                    major=10.0,
                    minor=4.0,
                    heading=0.3,
                    score=1.0,
                    flags=0,
                )
            )
    return rows


def _heatmaps_table(x, y):
    t_len, n_agents, n_kp = x.shape
    f, a, k = np.meshgrid(np.arange(t_len), np.arange(n_agents), np.arange(n_kp), indexing="ij")
    absent = np.isnan(x)
    return pd.DataFrame(
        {
            "video_id": "v1",
            "frame": f.ravel(),
            "agent": a.ravel() + 1,
            "keypoint": k.ravel(),
            "x": x.ravel(),
            "y": y.ravel(),
            "confidence": np.where(absent, np.nan, 0.5).ravel(),
            "var_x": np.where(absent, np.nan, 2.0).ravel(),
            "var_y": np.where(absent, np.nan, 3.0).ravel(),
            "cov_xy": np.where(absent, np.nan, 0.1).ravel(),
            "flags": absent.ravel().astype(int),
        }
    )


def _run(project_path):
    project = load_project(project_path, stages=STAGES)
    ctx = StageContext(
        project,
        FEATURES,
        stage_config(project, FEATURES),
        {s.name: s for s in STAGES},
        project.videos[0],
        project.videos,
    )
    run(ctx)
    return ctx, read_table(ctx.path(""), FEATURES.artifacts[0].spec).to_pandas()


def _trajectories(t_len=60, n_kp=3, seed=0):
    rng = np.random.default_rng(seed)
    base = np.cumsum(rng.normal(0, 1, (t_len, 2, 1, 2)), axis=0) + np.array(
        [[[50, 60]], [[120, 80]]]
    )
    pts = base + rng.normal(0, 5, (1, 2, n_kp, 2))
    x, y = pts[..., 0].copy(), pts[..., 1].copy()
    x[20:23, 1] = y[20:23, 1] = np.nan  # agent 2 leaves briefly ...
    x[40:50, 1] = y[40:50, 1] = np.nan  # ... and for longer
    return x, y


def test_stage_writes_every_frame_and_gt_equals_discovered(tmp_path):
    x, y = _trajectories()
    t_len = x.shape[0]
    disc = tmp_path / "disc"
    path = _project(disc, t_len, features={"max_gap": 4, "include_confidence": True})
    _write_segment(disc / "work", t_len, _tracks_rows(x, y))
    write_table(
        disc / "work" / "heatmaps" / "v1.parquet", _heatmaps_table(x, y), HEATMAPS.artifacts[0].spec
    )
    ctx, df = _run(path)
    assert df["frame"].tolist() == list(range(t_len)) and (df["video_id"] == "v1").all()
    assert all(df[c].dtype == np.float32 for c in df.columns[2:])
    assert df["a2_gap_flag"].to_numpy().nonzero()[0].tolist() == list(range(40, 50))
    assert df["a1_kp00_conf"].iloc[0] == pytest.approx(0.5)

    # The same keypoints as ground truth, in long format with names and without the absent rows.
    gt_root = tmp_path / "gt"
    path = _project(
        gt_root, t_len, features={"source": "gt", "max_gap": 4, "include_confidence": True}, gt=True
    )
    _write_segment(gt_root / "work", t_len, _tracks_rows(x, y))
    hm = _heatmaps_table(x, y).dropna(subset=["x"])
    names = {0: "ear", 1: "nose", 2: "tail"}  # sorted order = index order
    gt = pd.DataFrame(
        {
            "video_id": "v1",
            "frame": hm["frame"].astype("int32"),
            "agent": hm["agent"].map({1: "intruder", 2: "resident"}),
            "keypoint": hm["keypoint"].map(names),
            "x": hm["x"].astype("float32"),
            "y": hm["y"].astype("float32"),
            "visible": True,
        }
    )
    gt.to_parquet(gt_root / "gt.parquet")
    ctx_gt, df_gt = _run(path)
    assert ctx_gt.info["gt_mapping"]["agents"] == {"a1": "intruder", "a2": "resident"}
    assert ctx_gt.info["gt_mapping"]["keypoints"] == {"kp00": "ear", "kp01": "nose", "kp02": "tail"}
    assert "a1_kp00_conf" not in df_gt.columns
    assert set(df_gt.columns) == set(df.columns) - {c for c in df.columns if c.endswith("_conf")}
    # The heatmaps table stores float32, like the ground truth: identical inputs, identical features.
    pd.testing.assert_frame_equal(df_gt, df[df_gt.columns])


def test_bad_inputs_name_the_file_and_column(tmp_path):
    x, y = _trajectories(t_len=30)
    path = _project(tmp_path, 30)
    work = tmp_path / "work"
    _write_segment(work, 30, _tracks_rows(x, y))
    # A heatmaps table without 'confidence' (written behind the store's back).
    bad = conform(_heatmaps_table(x, y).drop(columns="confidence"), HEATMAPS.artifacts[0].spec)
    (work / "heatmaps").mkdir(parents=True)
    pq.write_table(bad, work / "heatmaps" / "v1.parquet")
    with pytest.raises(ArtifactError, match=r"v1\.parquet.*'confidence'"):
        _run(path)
    # A heatmaps table that lacks a frame.
    short = _heatmaps_table(x, y).query("frame != 7")
    write_table(work / "heatmaps" / "v1.parquet", short, HEATMAPS.artifacts[0].spec)
    with pytest.raises(ArtifactError, match="frame 7 has no rows"):
        _run(path)


def test_gt_with_a_wrong_agent_count_or_column_is_a_clear_error(tmp_path):
    x, y = _trajectories(t_len=20)
    path = _project(tmp_path, 20, features={"source": "gt"}, gt=True)
    _write_segment(tmp_path / "work", 20, _tracks_rows(x, y))
    rows = [
        dict(video_id="v1", frame=t, agent=a, keypoint="nose", x=1.0, y=2.0)
        for t in range(20)
        for a in (0, 1, 2)
    ]
    pd.DataFrame(rows).to_parquet(tmp_path / "gt.parquet")
    with pytest.raises(KeypointsGTError, match=r"gt\.parquet.*3 agent\(s\) \(0, 1, 2\).*agents: 2"):
        _run(path)
    pd.DataFrame(rows).drop(columns="keypoint").to_parquet(tmp_path / "gt.parquet")
    with pytest.raises(KeypointsGTError, match=r"gt\.parquet.*no column 'keypoint'"):
        _run(path)
    pd.DataFrame([dict(r, frame=r["frame"] + 100) for r in rows if r["agent"] < 2]).to_parquet(
        tmp_path / "gt.parquet"
    )
    with pytest.raises(ArtifactError, match=r"gt\.parquet.*'frame' has value 100"):
        _run(path)


def test_whole_frame_keypoints_of_the_single_agent_baseline(tmp_path):
    # masking: none writes agent 0 (the whole frame): features name it a0; masks stay a1, a2.
    x, y = _trajectories(t_len=20)
    path = _project(tmp_path, 20)
    _write_segment(tmp_path / "work", 20, _tracks_rows(x, y))
    table = _heatmaps_table(x[:, :1], y[:, :1]).assign(agent=0)
    write_table(tmp_path / "work" / "heatmaps" / "v1.parquet", table, HEATMAPS.artifacts[0].spec)
    _, df = _run(path)
    assert "a0_kp00_speed" in df.columns and "a0_gap_flag" in df.columns
    assert not any(c.startswith(("a1_", "a2_")) for c in df.columns)
    assert "mask_dist_a1_a2" in df.columns and len(df) == 20


@pytest.mark.parametrize(
    ("inputs", "extra"),
    [
        ("pose", []),
        ("pose_conf", ["conf"]),
        ("pose_conf_cov", ["conf", "var_x", "var_y", "cov_xy"]),
    ],
)
def test_input_presets_select_the_papers_classifier_inputs(inputs, extra):
    t_len, shape = 6, (6, 2, 2)
    rng = np.random.default_rng(0)
    values = {k: rng.random(shape) for k in ("confidence", "var_x", "var_y", "cov_xy")}
    kp = series(rng.random(shape) * 50, rng.random(shape) * 50, **values)
    tracks = TrackSeries(
        cx=np.full((t_len, 2), 10.0),
        cy=np.full((t_len, 2), 20.0),
        area=np.full((t_len, 2), 100.0),
        angle=np.zeros((t_len, 2)),
        major=np.full((t_len, 2), 20.0),
        minor=np.full((t_len, 2), 5.0),
    )
    # the preset replaces the switches, whatever they say
    cfg = FeaturesConfig(inputs=inputs, speed=True, include_covariance=True)
    f = compute_features(kp, FPS, cfg, tracks)
    per_kp = [f"a{a}_kp{k:02d}" for a in (1, 2) for k in (0, 1)]
    expected = [f"{p}_{c}" for c in ["x", "y", *extra] for p in per_kp]
    expected += [f"a{a}_{flag}" for flag in ("interp_flag", "gap_flag") for a in (1, 2)]
    assert sorted(f) == sorted(expected)
    np.testing.assert_allclose(f["a2_kp01_x"], kp.x[:, 1, 1], rtol=1e-6)
    if "conf" in extra:
        np.testing.assert_allclose(f["a1_kp00_conf"], values["confidence"][:, 0, 0], rtol=1e-6)
    if "cov_xy" in extra:
        np.testing.assert_allclose(f["a2_kp00_cov_xy"], values["cov_xy"][:, 1, 0], rtol=1e-6)
    # the default keeps the switches: speeds, distances, angles and mask features are there
    default = compute_features(kp, FPS, FeaturesConfig(), tracks)
    assert "a1_kp00_speed" in default and "mask_a1_area" in default
    assert not any(c.endswith("_conf") for c in default)
