"""The synthetic world: ground-truth consistency, determinism, behaviour, files and CLI."""

from __future__ import annotations

import argparse
import hashlib

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from bkind.project import load_project
from evaluation.synth import BOUTS, LABELS, SynthConfig, SynthConfigError, World, make_dataset
from evaluation.synth.behaviour import ORDER, plan_schedule, shares
from evaluation.synth.bodies import F
from evaluation.synth.world import _segment_closest
from pipeline.masks import decode_label_map
from pipeline.video import probe

# ---------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"agents": 0}, "agents"),
        ({"agents": 21}, "agents"),
        ({"agents": 2.0}, "agents"),
        ({"agents": True}, "agents"),
        ({"frames": 0}, "frames"),
        ({"videos": 1}, "videos"),
        ({"width": 32}, "width"),
        ({"height": 10_000}, "height"),
        ({"width": 255}, "width/height"),
        ({"fps": 0}, "fps"),
        ({"fps": float("nan")}, "fps"),
        ({"appearance": "striped"}, "appearance"),
        ({"body": "cat"}, "body"),
        ({"frame_format": "avi"}, "frame_format"),
        ({"blur": "yes"}, "blur"),
        ({"test_videos": 2}, "test_videos"),
        ({"body_length": 0.9}, "body_length"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(SynthConfigError, match=rf"SynthConfig\.{field}"):
        SynthConfig(**kwargs)


def test_odd_size_is_fine_for_png_frames():
    assert SynthConfig(width=255, height=97, frame_format="png").width == 255


# ---------------------------------------------------------------------------- ground truth


def _visible_in_own_mask(world: World, frames) -> float:
    hits = total = 0
    for i in frames:
        fr = world.render(i)
        px = np.floor(fr.keypoints + 0.5).astype(int)
        for a in range(world.agents):
            vis = fr.visible[a]
            under = fr.label_map[px[a, vis, 1], px[a, vis, 0]]
            hits += int(np.sum(under == a + 1))
            total += int(vis.sum())
    assert total > 0
    return hits / total


@pytest.mark.parametrize("body", ["mouse", "fly"])
def test_visible_keypoints_lie_in_their_own_mask(body):
    world = World(SynthConfig(body=body, frames=300, seed=3), 0)
    assert _visible_in_own_mask(world, range(0, 300, 4)) >= 0.95


def test_occluded_keypoints_stay_in_the_table_as_invisible():
    world = World(SynthConfig(frames=900, seed=1), 0)
    mount = [b for b in world.schedule if b.label == "mount"]
    assert mount, "seed 1 has a mount bout"
    b = mount[0]
    frames = list(range(b.start + b.frames // 3, b.stop))
    hidden = [~world.render(i).visible[1] for i in frames[::3]]
    # the mounted partner's keypoints are covered by the actor for much of the bout
    assert np.mean(hidden) > 0.2
    assert world.keypoints.shape == (900, 2, 8, 2)


def test_same_appearance_agents_touch_and_merge():
    cfg = SynthConfig()  # the default video: two identical mice
    world = World(cfg, 0)
    kernel = np.ones((3, 3), np.uint8)
    touching = merged = n = 0
    for i in range(0, cfg.frames, 3):
        fr = world.render(i)
        n += 1
        m1 = (fr.label_map == 1).astype(np.uint8)
        m2 = (fr.label_map == 2).astype(np.uint8)
        if not (m1.any() and m2.any()):
            continue
        if np.any(cv2.dilate(m1, kernel) & m2):
            touching += 1
            count, _ = cv2.connectedComponents((fr.label_map > 0).astype(np.uint8), connectivity=8)
            merged += count == 2  # background + one blob holding both animals
    assert touching / n > 0.1
    assert merged > 0
    assert world.coats[0] == world.coats[1]


def test_different_appearance_has_distinct_coats():
    world = World(SynthConfig(appearance="different", frames=10), 0)
    assert world.coats[0] != world.coats[1]


def test_ten_agents_render_with_identities():
    cfg = SynthConfig(agents=10, frames=30, seed=5)
    world = World(cfg, 0)
    fr = world.render(29)
    assert set(np.unique(fr.label_map)) - {0} <= set(range(1, 11))
    assert len(set(np.unique(fr.label_map)) - {0}) >= 8
    assert fr.keypoints.shape == (10, 8, 2) and fr.visible.shape == (10, 8)


def test_leave_fov_agents_leave_and_return():
    cfg = SynthConfig(frames=1800, leave_fov=True, seed=2)
    world = World(cfg, 0)
    kp, m = (
        world.keypoints,
        0.4 * world.body.length,
    )  # margin: the body's width around its keypoints
    outside = (
        (kp[..., 0] < -m)
        | (kp[..., 0] >= cfg.width + m)
        | (kp[..., 1] < -m)
        | (kp[..., 1] >= cfg.height + m)
    )
    gone = outside.all(axis=2)  # (frames, agents): agent entirely out of view
    frames, agents = np.nonzero(gone)
    assert len(frames) > 0
    f, a = int(frames[0]), int(agents[0])
    assert not gone[f:, a].all(), "the agent comes back"
    fr = world.render(f)
    assert not fr.visible[a].any() and not np.any(fr.label_map == a + 1)


def test_streaming_matches_random_access():
    world = World(SynthConfig(frames=20, width=128, height=128, seed=4), 0)
    streamed = list(world.frames(5, 8))
    assert [f.index for f in streamed] == [5, 6, 7]
    again = world.render(6)
    assert np.array_equal(streamed[1].rgb, again.rgb)
    assert np.array_equal(streamed[1].label_map, again.label_map)
    with pytest.raises(IndexError):
        world.render(20)


# ---------------------------------------------------------------------------- behaviour


@pytest.mark.parametrize("seed", range(6))
def test_label_shares_fall_in_configured_ranges(seed):
    n = 900
    bouts = plan_schedule(n, 30.0, np.random.default_rng(seed))
    s = shares(bouts, n)
    for label, spec in BOUTS.items():
        lo, hi = spec.share
        assert lo <= s[label] <= hi, (label, s[label])
    ordered = [s[k] for k in ORDER]
    assert ordered == sorted(ordered, reverse=True)  # other > investigation > mount > attack
    assert bouts[0].start == 0 and bouts[-1].stop == n
    assert all(a.stop == b.start for a, b in zip(bouts, bouts[1:], strict=False))


def test_bout_durations_are_realistic():
    bouts = plan_schedule(9000, 30.0, np.random.default_rng(0))
    for b in bouts[1:-1]:  # first and last bouts are cut by the video's ends
        lo, hi = BOUTS[b.label].duration_s
        assert lo * 30 - 1 <= b.frames <= hi * 30 + 1


def test_single_agent_is_all_other():
    world = World(SynthConfig(agents=1, frames=60), 0)
    assert set(world.labels) == {"other"}


def test_motion_acts_out_the_labels():
    """Keypoint geometry, not just the schedule, carries the behaviour."""
    cfg = SynthConfig(frames=3000, seed=0)
    world = World(cfg, 0)
    L = world.body.length
    P = world.poses.astype(float)
    th = P[:, 1, F["heading"]]
    fwd = np.stack([np.cos(th), np.sin(th)], 1)
    nose = world.keypoints[:, 0, 0].astype(float)
    near, far = _segment_closest(
        nose, nose, P[:, 1, :2] - 0.45 * L * fwd, P[:, 1, :2] + 0.45 * L * fwd
    )
    nose_gap = np.linalg.norm(near - far, axis=1) / L
    centre_gap = np.linalg.norm(P[:, 0, :2] - P[:, 1, :2], axis=1) / L
    speed = np.r_[0.0, np.linalg.norm(np.diff(P[:, :, :2], axis=0), axis=2)[:, 0]] * cfg.fps / L
    lab = world.labels
    assert np.mean(nose_gap[lab == "investigation"] < 0.3) > 0.75
    assert np.median(nose_gap[lab == "other"]) > 2 * np.median(nose_gap[lab == "investigation"])
    assert np.median(speed[lab == "chase"]) > 3 * np.median(speed[lab == "other"])
    assert np.mean(centre_gap[lab == "mount"] < 0.5) > 0.8
    jerk = np.abs(np.diff(speed, prepend=0.0))
    turn = (
        np.abs(np.diff(np.unwrap(P[:, 0, F["heading"]]), prepend=P[0, 0, F["heading"]])) * cfg.fps
    )
    assert np.median(jerk[lab == "attack"]) > 3 * np.median(jerk[lab == "other"])
    assert np.median(turn[lab == "attack"]) > 1.3 * np.median(turn[lab == "chase"])
    assert np.median(speed[lab == "attack"]) > 2 * np.median(speed[lab == "investigation"])


# ---------------------------------------------------------------------------- files


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(frames=60, videos=3, width=128, height=96, seed=7)
    return out, cfg, make_dataset(out, cfg)


def test_project_yaml_loads_and_splits_by_video(dataset):
    out, cfg, path = dataset
    raw = yaml.safe_load(path.read_text())
    assert raw["workdir"] == "work" and raw["stages"] == {} and raw["agents"] == 2
    project = load_project(path)
    assert [v.id for v in project.videos] == ["synth00", "synth01", "synth02"]
    assert [v.split for v in project.videos] == ["train", "train", "test"]
    assert project.workdir == (out / "work").resolve()
    v = project.videos[0]
    assert v.fps == cfg.fps and v.labels and v.keypoints_gt and v.masks_gt
    info = probe(v.path)
    assert (info.n_frames, info.width, info.height) == (60, 128, 96)


def test_tables_follow_the_contracts(dataset):
    out, cfg, _ = dataset
    kp = pq.read_table(out / "gt/synth00.keypoints.parquet")
    assert str(kp.schema.field("frame").type) == "int32"
    assert str(kp.schema.field("agent").type) == "int16"
    assert str(kp.schema.field("x").type) == "float"
    assert str(kp.schema.field("visible").type) == "bool"
    assert kp.num_rows == 60 * 2 * 8
    df = kp.to_pandas()
    assert set(df.agent) == {1, 2} and df.keypoint.iloc[0] == "nose"
    masks = pq.read_table(out / "gt/synth00.masks.parquet").to_pandas()
    assert list(masks.frame) == list(range(60))
    lm = decode_label_map(masks.labels_png.iloc[10])
    assert lm.shape == (96, 128) and set(np.unique(lm)) <= {0, 1, 2}
    world = World(cfg, 0)
    assert np.array_equal(lm, world.render(10).label_map)
    labels = pq.read_table(out / "labels/synth00.parquet").to_pandas()
    assert len(labels) == 60 and set(labels.behavior) <= set(LABELS)


def _digest(folder) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_different_seed_differs(tmp_path):
    cfg = SynthConfig(frames=24, width=96, height=96, frame_format="png", seed=11)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    make_dataset(a, cfg)
    make_dataset(b, cfg)
    make_dataset(c, SynthConfig(frames=24, width=96, height=96, frame_format="png", seed=12))
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db
    assert "videos/synth00/000023.png" in da
    for name in (
        "gt/synth00.keypoints.parquet",
        "videos/synth00/000005.png",
        "gt/synth01.masks.parquet",
    ):
        assert da[name] != dc[name]


# ---------------------------------------------------------------------------- CLI


def test_cli_writes_a_dataset(tmp_path):
    from bkind.cli import main

    out = tmp_path / "cli"
    rc = main(["-q", "synth", str(out), "--frames", "12", "--size", "96x64", "--agents", "3",
               "--format", "png", "--body", "fly", "--seed", "3", "--leave-fov"])  # fmt: skip
    assert rc == 0
    project = load_project(out / "project.yaml")
    assert project.agents == 3 and len(list((out / "videos/synth01").glob("*.png"))) == 12


def test_cli_rejects_bad_sizes_and_configs(tmp_path, capsys):
    from bkind.cli import main
    from bkind.commands.synth import parse_size

    assert parse_size("1024x570") == (1024, 570)
    with pytest.raises(argparse.ArgumentTypeError, match="WIDTHxHEIGHT"):
        parse_size("256")
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path), "--size", "256by256"])
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["-q", "synth", str(tmp_path), "--agents", "0"]) == 2
