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

import stages.features.run as features_run
from bkind.project import load_project
from pipeline.config import stage_config
from pipeline.keypoints_gt import KeypointsGTError
from pipeline.masks import MASKS_SCHEMA, encode_label_map
from pipeline.stage import Artifact, Stage, StageContext
from pipeline.store import ArtifactError, TableWriter, conform, read_table, write_table
from stages.features import STAGE as FEATURES
from stages.features import FeaturesConfig
from stages.features.compute import (
    ChunkedFeatures,
    KeypointSeries,
    TrackSeries,
    _RunningSmooth,
    apply_gaps,
    body_axis,
    compute_features,
    compute_features_chunked,
    feature_halo,
    frame_chunks,
    plan_gaps,
    smooth,
)
from stages.features.run import heatmaps_series, run, tracks_series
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


def _bits(a):
    return np.asarray(a, np.float32).view(np.uint32)


def _assert_same_bits(got, expected):
    assert list(got) == list(expected)
    for name in expected:
        assert got[name].dtype == expected[name].dtype == np.float32, name
        bad = np.flatnonzero(_bits(got[name]) != _bits(expected[name]))
        assert not len(bad), f"{name}: frames {bad[:10].tolist()} differ"


def _gappy_video(t_len=157, seed=3):
    """Two rotating three-point bodies and their tracks, with NaN gaps (max_gap 4 in mind) of
    every kind across the chunk borders of 7 and 50 frames and at the ends of the video."""
    rng = np.random.default_rng(seed)
    t = np.arange(t_len)
    heading = np.stack([0.09 * t, np.pi - 0.05 * t + 0.3 * np.sin(t / 9)], 1)  # (T, N), full turns
    centre = np.stack(
        [
            np.stack([100 + 20 * np.cos(t / 30), 80 + 15 * np.sin(t / 25)], -1),
            np.stack([160 - 0.4 * t, 90 + 0.2 * t], -1),
        ],
        1,
    )  # (T, N, 2)
    offs = np.array([12.0, 0.0, -8.0])  # keypoint 0 at the front
    x = centre[..., None, 0] + np.cos(heading)[..., None] * offs + rng.normal(0, 0.5, (t_len, 2, 3))
    y = centre[..., None, 1] + np.sin(heading)[..., None] * offs + rng.normal(0, 0.5, (t_len, 2, 3))
    gaps = [  # (agent, keypoints, first frame, length)
        (0, [0], 0, 3),  # at the start: never filled
        (1, [0, 1, 2], 5, 4),  # = max_gap, across the border at 7: filled
        (0, [0, 1, 2], 12, 5),  # > max_gap, across 14: missing, the axis run breaks
        (1, [1], 27, 2),  # across 28
        (0, [1], 48, 6),  # > max_gap, across 50
        (1, [0, 1, 2], 46, 8),  # across 49 and 50
        (1, [2], 98, 4),  # across 98 and 100
        (0, [2], 99, 1),
        (0, [0, 1], 104, 11),  # long, across 105 and 112
        (1, [0], 150, 7),  # to the end: never filled
        (0, [1, 2], 154, 3),
    ]
    for n, kps, start, length in gaps:
        x[start : start + length, n, kps] = np.nan
        y[start : start + length, n, kps] = np.nan
    values = {k: rng.random((t_len, 2, 3)) for k in ("confidence", "var_x", "var_y", "cov_xy")}
    kp = series(x, y, **values)
    cx, cy = centre[..., 0].copy(), centre[..., 1].copy()
    cx[12:17, 0] = cy[12:17, 0] = np.nan  # the mask is gone where the keypoints are
    cx[60:63, 0] = cy[60:63, 0] = np.nan  # track gaps of their own, across 63 ...
    cx[140:149, 1] = cy[140:149, 1] = np.nan  # ... and 147, longer than max_gap
    tracks = TrackSeries(
        cx=cx,
        cy=cy,
        area=100 + rng.random((t_len, 2)),
        angle=heading % np.pi,
        major=20 + rng.random((t_len, 2)),
        minor=5 + rng.random((t_len, 2)),
    )
    return kp, tracks


@pytest.mark.parametrize("chunk", [1, 7, 50])
@pytest.mark.parametrize(
    "cfg",
    [
        FeaturesConfig(max_gap=4),
        FeaturesConfig(max_gap=4, smoothing=5, include_confidence=True, include_covariance=True),
        FeaturesConfig(max_gap=0, smoothing=3),
        FeaturesConfig(max_gap=9, smoothing=7),
    ],
    ids=["gap4", "gap4-smooth5-conf-cov", "gap0-smooth3", "gap9-smooth7"],
)
def test_chunked_features_equal_the_whole_video_to_the_bit(chunk, cfg):
    kp, tracks = _gappy_video()
    whole = compute_features(kp, FPS, cfg, tracks)
    # The axis orientation is decided over runs that cross many chunks, and the axis turns
    # round several times: both must survive the chunking.
    assert np.isnan(whole["a1_axis_cos"]).any() and np.isfinite(whole["a1_axis_cos"]).sum() > 100
    _assert_same_bits(compute_features_chunked(kp, FPS, cfg, tracks, chunk), whole)
    # Videos shorter than the context of one chunk, down to a single frame.
    for t_len in (1, 2, 3, 4, 9):
        short = KeypointSeries(*(getattr(kp, n)[:t_len] for n in ("x", "y", "confidence")))
        few = TrackSeries(
            **{
                n: getattr(tracks, n)[:t_len]
                for n in ("cx", "cy", "area", "angle", "major", "minor")
            }
        )
        _assert_same_bits(
            compute_features_chunked(short, FPS, cfg, few, chunk),
            compute_features(short, FPS, cfg, few),
        )


@pytest.mark.parametrize("chunk", [7, 50])
@pytest.mark.parametrize("window", [3, 9])
def test_the_running_sums_of_the_smoothing_carry_over_to_the_bit(chunk, window):
    # A window's sum is a difference of running sums from frame 0, whose rounding depends on
    # every earlier frame: restarting them per chunk changes float64 bits (which the float32
    # features seldom show on a short video, so this compares the float64 values).
    rng = np.random.default_rng(5)
    values = 1000 + rng.normal(0, 50, (400, 2, 3))
    values[rng.random(values.shape) < 0.1] = np.nan
    whole = smooth(values, window)
    halo = feature_halo(FeaturesConfig(smoothing=window))
    smoother = _RunningSmooth(window, len(values))
    for c in frame_chunks(len(values), chunk, halo):
        got = smoother(values[c.start : c.stop], c)[c.core]
        np.testing.assert_array_equal(
            got.view(np.uint64), whole[c.core_start : c.core_stop].view(np.uint64)
        )


def test_chunks_and_their_context():
    chunks = frame_chunks(20, 8, feature_halo(FeaturesConfig(max_gap=2, smoothing=3)))
    assert feature_halo(FeaturesConfig(max_gap=2, smoothing=3)) == 2 + 1 + 3
    assert [(c.start, c.stop, c.core_start, c.core_stop) for c in chunks] == [
        (0, 14, 0, 8),
        (2, 20, 8, 16),
        (10, 20, 16, 20),
    ]
    assert chunks[1].core == slice(6, 14)
    with pytest.raises(ValueError, match="chunk_frames"):
        frame_chunks(20, 0, 3)
    stream = ChunkedFeatures(FPS, FeaturesConfig(), 20, 1, 8)
    with pytest.raises(RuntimeError, match="orient"):
        next(stream.compute([]))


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


def _stage_project(tmp_path, x, y, heatmaps=None, tracks=None, features=None):
    t_len = x.shape[0]
    path = _project(tmp_path, t_len, features=features)
    _write_segment(tmp_path / "work", t_len, _tracks_rows(x, y) if tracks is None else tracks)
    write_table(
        tmp_path / "work" / "heatmaps" / "v1.parquet",
        _heatmaps_table(x, y) if heatmaps is None else heatmaps,
        HEATMAPS.artifacts[0].spec,
    )
    return path


def _whole_video_table(ctx):
    """The features table as the stage made it before it streamed: whole tables, one pass."""
    n_frames, n_agents = ctx.video_frames, ctx.project.agents
    hm = ctx.upstream_path("heatmaps")
    kp = heatmaps_series(read_table(hm), n_frames, n_agents, hm)
    tr = ctx.upstream_path("segment", "tracks")
    tracks = tracks_series(read_table(tr), n_frames, n_agents, tr)
    return compute_features(kp, FPS, ctx.config, tracks if ctx.config.mask_features else None)


@pytest.mark.parametrize(
    "features",
    [{"max_gap": 4}, {"max_gap": 2, "smoothing": 5, "include_confidence": True}],
    ids=["gap4", "gap2-smooth5-conf"],
)
def test_the_stage_streams_chunks_and_writes_the_same_table(tmp_path, monkeypatch, features):
    # Chunks of 7 frames; batches of 5 rows, so frames are split between batches.
    monkeypatch.setattr(features_run, "CHUNK_FRAMES", 7)
    monkeypatch.setattr(features_run, "BATCH_ROWS", 5)
    x, y = _trajectories(t_len=60)
    x[:2, 0, 1] = y[:2, 0, 1] = np.nan  # a gap at the start ...
    x[-3:, 1] = y[-3:, 1] = np.nan  # ... and one at the end
    tracks = [r for r in _tracks_rows(x, y) if not (r["agent"] == 1 and 12 <= r["frame"] < 16)]
    path = _stage_project(tmp_path, x, y, tracks=tracks, features=features)
    written = []
    write = TableWriter.write
    monkeypatch.setattr(TableWriter, "write", lambda w, t: written.append(len(t)) or write(w, t))
    ctx, df = _run(path)
    ctx.video_frames = len(x)
    expected = _whole_video_table(ctx)
    assert list(df.columns) == ["video_id", "frame", *expected]
    assert df["frame"].tolist() == list(range(60)) and (df["video_id"] == "v1").all()
    _assert_same_bits({c: df[c].to_numpy() for c in expected}, expected)
    assert written == [7] * 8 + [4]  # one batch of rows per chunk
    assert ctx.info["features"] == len(expected) and ctx.info["keypoints"] == 3


def test_tables_out_of_frame_order_are_read_whole_with_the_same_result(
    tmp_path, monkeypatch, caplog
):
    monkeypatch.setattr(features_run, "CHUNK_FRAMES", 7)
    monkeypatch.setattr(features_run, "BATCH_ROWS", 16)
    x, y = _trajectories(t_len=40)
    path = _stage_project(tmp_path / "sorted", x, y)
    _, sorted_df = _run(path)
    shuffled = _heatmaps_table(x, y).sample(frac=1, random_state=0)
    tracks = pd.DataFrame(_tracks_rows(x, y)).sample(frac=1, random_state=1)
    path = _stage_project(tmp_path / "shuffled", x, y, heatmaps=shuffled, tracks=tracks)
    with caplog.at_level("WARNING", logger="stages.features.run"):
        _, df = _run(path)
    assert caplog.text.count("not in frame order") == 2  # heatmaps and tracks
    pd.testing.assert_frame_equal(df, sorted_df)


def _first_error(fn):
    try:
        fn()
    except ArtifactError as exc:
        return str(exc)
    return None


@pytest.mark.parametrize("batch_rows", [3, 65_536])
def test_streamed_tables_fail_with_the_whole_table_errors(
    tmp_path, monkeypatch, caplog, batch_rows
):
    # Each broken table gives the error the whole-table readers give, in the same order.
    monkeypatch.setattr(features_run, "CHUNK_FRAMES", 4)
    monkeypatch.setattr(features_run, "BATCH_ROWS", batch_rows)
    x, y = _trajectories(t_len=12)
    hm = _heatmaps_table(x, y)
    tr = pd.DataFrame(_tracks_rows(x, y))
    last = len(hm) - 1
    # Rows stay in frame order (the streamed checks), but for the last case (read whole).
    broken_heatmaps = {
        "missing frame": hm.query("frame != 7"),
        "missing rows": hm.drop(index=[50, 51]),
        "missing last frame": hm.query("frame != 11"),
        # frame 6 is rows 36..41: (6, 2, 2) is repeated before (6, 1, 0), which is reported
        "duplicates": hm.iloc[[*range(42), 41, 36, *range(42, len(hm))]],
        "frame out of range": hm.assign(frame=np.where(hm.index == last, 12, hm["frame"])),
        "negative frame": hm.assign(frame=np.where(hm.index == 0, -1, hm["frame"])),
        "frame, then agent": hm.assign(
            frame=np.where(hm.index == last, 12, hm["frame"]),
            agent=np.where(hm.index == 20, 3, hm["agent"]),
        ),
        "agent out of range": hm.assign(agent=np.where(hm.index == 20, 3, hm["agent"])),
        "negative keypoint": hm.assign(keypoint=np.where(hm.index == 20, -1, hm["keypoint"])),
        "empty": hm.iloc[:0],
        "whole frame, negative agent": hm.query("agent == 1").assign(
            agent=lambda d: np.where(np.arange(len(d)) == 9, -1, 0)
        ),
        "whole frame, duplicate": pd.concat([hm.query("agent == 1").iloc[:5]] * 2)
        .sort_values("frame", kind="stable")
        .assign(agent=0),
        "out of order, duplicate": hm.iloc[[*range(40), 38, 31, *range(40, len(hm))]],
    }
    broken_tracks = {
        "duplicate track": pd.concat([tr.iloc[:9], tr.iloc[[8]], tr.iloc[9:]]),
        "track frame out of range": tr.assign(
            frame=np.where(tr.index == tr.index[-1], 12, tr["frame"])
        ),
        "track agent out of range": tr.assign(agent=np.where(tr.index == 5, 0, tr["agent"])),
    }
    cases = [(k, v, None) for k, v in broken_heatmaps.items()]
    cases += [(k, None, v.to_dict("records")) for k, v in broken_tracks.items()]
    for i, (name, heatmaps, tracks) in enumerate(cases):
        path = _stage_project(tmp_path / str(i), x, y, heatmaps=heatmaps, tracks=tracks)
        hm_path = tmp_path / str(i) / "work" / "heatmaps" / "v1.parquet"
        tr_path = tmp_path / str(i) / "work" / "segment" / "v1.tracks.parquet"

        def whole():
            heatmaps_series(read_table(hm_path), 12, 2, hm_path)  # noqa: B023
            tracks_series(read_table(tr_path), 12, 2, tr_path)  # noqa: B023

        expected = _first_error(whole)
        assert expected is not None, name
        assert _first_error(lambda: _run(path)) == expected, name  # noqa: B023
        assert not (tmp_path / str(i) / "work" / "features").exists() or not any(
            (tmp_path / str(i) / "work" / "features").iterdir()
        ), name
    # Only the table out of order was read whole by the stage.
    assert caplog.text.count("not in frame order") == 1
