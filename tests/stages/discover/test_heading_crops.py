"""Heading-aligned agent crops: geometry, training pairs (same window), predict, and a real run."""

from __future__ import annotations

from dataclasses import asdict, replace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from stages.discover import DiscoverConfig
from stages.discover.data import VideoSource, build_training_data
from stages.discover.geometry import Pose, agent_crop, crop_angle, mask_pose
from stages.segment.measure import TrackRows, measure_label_map
from tests.stages.discover.conftest import render_ellipses, tiny_config, write_video


def _animal(theta: float, h: int = 160, w: int = 200):
    """A 2-tone ellipse at (110, 70) along ``theta``: the bright end is its head."""
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, (110, 70), (36, 12), np.degrees(theta), 0, 360, 1, -1)
    head = np.zeros_like(mask)
    hx, hy = 110 + 24 * np.cos(theta), 70 + 24 * np.sin(theta)
    cv2.circle(head, (round(hx), round(hy)), 10, 1, -1)
    frame = np.where(mask > 0, np.where(head > 0, 250, 120), 20).astype(np.uint8)
    return np.repeat(frame[..., None], 3, axis=2), mask


@pytest.mark.parametrize("heading", [0.3, 0.3 + np.pi, -2.0, 1.2])
def test_heading_crop_faces_plus_x_and_maps_points_and_covariances_back(heading):
    frame, labels = _animal(heading)
    pose = mask_pose(labels == 1)
    # The tracks' heading is the axis angle or the axis angle + pi.
    assert abs(np.sin(pose.theta - heading)) < 0.02
    pose = replace(pose, heading=heading)
    size, crop = 64, 120.0
    img, own, affine = agent_crop(frame, labels, 1, pose, crop, size, "heading")
    c = (size - 1) / 2
    ys, xs = np.nonzero(img[..., 0] > 200)
    assert xs.mean() > c + 5 and abs(ys.mean() - c) < 1.5  # the head is to the right
    assert own.sum() > 0 and own.max() == 1
    # A point along the heading, d frame pixels ahead, lands d * scale to the right of centre.
    s = size / crop
    ahead = np.array([pose.cx, pose.cy]) + 20 * np.array([np.cos(heading), np.sin(heading)])
    np.testing.assert_allclose(affine.apply(ahead), [c + 20 * s, c], atol=1e-9)
    # Round trip to frame pixels: points and covariances exactly.
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, size, (10, 2))
    back = affine.inverse().apply(pts)
    np.testing.assert_allclose(affine.apply(back), pts, atol=1e-9)
    a = rng.normal(size=(10, 2, 2))
    cov = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    back_cov = affine.inverse().apply_cov(cov)
    np.testing.assert_allclose(affine.apply_cov(back_cov), cov, atol=1e-9)
    # The covariance is rotated by the heading and scaled by the crop: A^-1 C A^-T.
    rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    np.testing.assert_allclose(back_cov, rot @ cov @ rot.T / s**2, atol=1e-9)
    # The unsigned axis gives the same crop or its half-turn.
    img_axis, _, _ = agent_crop(frame, labels, 1, pose, crop, size, "major_axis")
    same = np.abs(img_axis.astype(int) - img.astype(int)).mean()
    turned = np.abs(img_axis[::-1, ::-1].astype(int) - img.astype(int)).mean()
    assert min(same, turned) < 3


def test_crop_angle_needs_a_heading():
    pose = Pose(10.0, 10.0, 0.5, 5.0)
    assert crop_angle(pose, "none") == 0.0 and crop_angle(pose, "major_axis") == 0.5
    with pytest.raises(ValueError, match="heading"):
        crop_angle(pose, "heading")
    assert crop_angle(replace(pose, heading=0.5 + np.pi), "heading") == 0.5 + np.pi


def _tracks_file(folder, video_id: str, labels: np.ndarray, n_agents: int = 2):
    """The segment stage's tracks table (with the motion-resolved heading) for label maps."""
    rows = TrackRows(video_id)
    for f, lab in enumerate(labels):
        for slot, shape in measure_label_map(lab, n_agents).items():
            rows.add(f, slot, shape, 1.0, 0)
    path = folder / f"{video_id}.tracks.parquet"
    pq.write_table(rows.table(), path)
    return path


@pytest.fixture(scope="module")
def heading_video(tmp_path_factory):
    root = tmp_path_factory.mktemp("heading")
    frames, labels = render_ellipses(24, 64, absent=((5, 2),))
    video, masks = write_video(root, "ell", frames, labels)
    return video, masks, _tracks_file(root, "ell", labels), frames, labels


@pytest.mark.parametrize("window", ["same", "own"])
def test_training_pairs_cut_t_plus_gap_with_the_window_of_t(heading_video, window):
    video, masks, tracks, frames, labels = heading_video
    cfg = tiny_config(input="crop", align="heading", crop_window=window, crop_size=40.0)
    data = build_training_data([VideoSource("ell", video, masks, tracks)], cfg, n_agents=2)
    table = pq.read_table(tracks).to_pandas().set_index(["frame", "agent"])
    assert len(data.pairs) > 0
    for a, b in data.pairs[:: max(1, len(data.pairs) // 8)]:
        _, t, agent = data.index[a]
        _, u, agent_u = data.index[b]
        assert agent == agent_u and u == t + cfg.frame_gap
        window_frame = t if window == "same" else u
        pose = replace(
            mask_pose(labels[window_frame] == agent),
            heading=float(table.loc[(window_frame, agent), "heading"]),
        )
        img, own, _ = agent_crop(
            frames[u], labels[u], agent, pose, 40.0, 32, "heading", isolate=cfg.isolate
        )
        np.testing.assert_array_equal(data.labels[b], own)
        np.testing.assert_array_equal(data.images[b], img)
    if window == "same":
        # Frame t+T is a sample of its own in t's window: more samples than frames x agents.
        assert len(data.images) > len({tuple(r) for r in data.index})
    # The heading comes from the tracks: without them, a clear error.
    with pytest.raises(ValueError, match="tracks"):
        build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)


class _FixedHead(torch.nn.Module):
    """Stands in for the keypoint head: the same (K, h, w) logits for every image."""

    def __init__(self, logits):
        super().__init__()
        self.register_buffer("logits", torch.as_tensor(logits, dtype=torch.float32))

    def forward(self, feats):
        return self.logits.expand(feats[0].shape[0], -1, -1, -1)


def test_predict_uses_the_tracks_heading_for_each_crop():
    from stages.discover.inference import predict, select_tracks, tracks_by_frame
    from stages.discover.model import BKinD

    size, crop, stride = 32, 80.0, 4  # heatmaps at 1/4 of the input
    hm = size // stride
    logits = np.full((1, hm, hm), -1e4)
    px, py = hm // 2 + 2, hm // 2  # one cell ahead of the centre along +x of the crop
    logits[0, py, px] = 0.0
    cfg = asdict(DiscoverConfig(keypoints=1, image_size=size, input="crop", align="heading"))
    cfg.update(n_copies=1, n_agents=1, crop_size=crop)
    model = BKinD(cfg).eval()
    model.head = _FixedHead(logits)
    headings = [0.3, 0.3 + np.pi]  # the same mask, facing either way
    frame, labels = _animal(0.3)
    pose = mask_pose(labels == 1)
    rows = TrackRows("v")
    for f in range(2):
        for slot, shape in measure_label_map(labels, 1).items():
            rows.add(f, slot, shape, 1.0, 0)
    table = rows.table().to_pandas()
    table["heading"] = np.float32(headings)
    tracks = select_tracks(tracks_by_frame(table, 1), np.array([0, 1, 2]))
    assert np.isnan(tracks["heading"][2]).all()
    frames = np.stack([frame] * 3)
    maps = np.stack([labels, labels, np.zeros_like(labels)])
    out = predict(model, cfg, frames, maps, n_agents=1, tracks=tracks)
    assert out["present"].tolist() == [[True], [True], [False]]
    # The cell's offset from the crop centre (input pixels), turned by the heading, in frame px.
    d = (np.array([px, py]) + 0.5) * stride - 0.5 - (size - 1) / 2
    for i, h in enumerate(headings):
        rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
        expect = np.array([pose.cx, pose.cy]) + rot @ d * crop / size
        np.testing.assert_allclose([out["x"][i, 0, 0], out["y"][i, 0, 0]], expect, atol=1e-2)
    with pytest.raises(ValueError, match="align: heading"):
        predict(model, cfg, frames, maps, n_agents=1)


def test_segment_discover_heatmaps_with_heading_crops(tmp_path):
    """The real stages: keypoints of heading-aligned crops land inside their agents' masks."""
    import pandas as pd
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.masks import read_masks
    from stages.discover import STAGE as DISCOVER
    from stages.discover.inference import load_model
    from stages.heatmaps import STAGE as HEATMAPS
    from stages.segment import STAGE as SEGMENT

    path = make_dataset(
        tmp_path, SynthConfig(agents=2, frames=30, videos=2, width=96, height=96, seed=1)
    )
    raw = yaml.safe_load(path.read_text())
    raw["device"] = "cpu"
    raw["stages"] = {
        "discover": {
            "input": "crop",
            "align": "heading",
            "image_size": 32,
            "keypoints": 3,
            "width": 0.0625,
            "epochs": 1,
            "steps_per_epoch": 4,
            "batch_size": 4,
            "frame_gap": 3,
            "target_scale": 0.5,
            "augment_rotate": 15.0,
            "augment_brightness": 0.2,
            "overlay_samples": 1,
        },
        "heatmaps": {"batch_size": 8},
    }
    path.write_text(yaml.safe_dump(raw))
    stages = [SEGMENT, DISCOVER, HEATMAPS]
    project = load_project(path, stages=stages)
    Runner(project, stages=stages).run()
    _, config = load_model(project.workdir / "discover" / "model.pt")
    assert config["align"] == "heading" and config["crop_window"] == "same"
    for video in project.videos:
        work = project.workdir
        tracks = pd.read_parquet(work / "segment" / f"{video.id}.tracks.parquet")
        present = tracks["area"] > 0
        assert tracks.loc[present, "heading"].notna().all()
        assert tracks.loc[~present, "heading"].isna().all()
        kp = pd.read_parquet(work / "heatmaps" / f"{video.id}.parquet")
        _, maps = read_masks(work / "segment" / f"{video.id}.masks.parquet")
        kp = kp.merge(tracks.loc[present, ["frame", "agent"]], on=["frame", "agent"])
        ok = kp.dropna(subset=["x", "y"])
        assert len(ok) > 0.9 * len(kp)  # every agent the segment found (bar tiny masks)
        xi = np.round(ok["x"].to_numpy()).astype(int)
        yi = np.round(ok["y"].to_numpy()).astype(int)
        fi, agent = ok["frame"].to_numpy(), ok["agent"].to_numpy()
        # Within one pixel of the agent's own mask (the soft-argmax of a gated heatmap).
        near = np.zeros(len(ok), bool)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                yy = np.clip(yi + dy, 0, maps.shape[1] - 1)
                xx = np.clip(xi + dx, 0, maps.shape[2] - 1)
                near |= maps[fi, yy, xx] == agent
        assert near.mean() > 0.9, (video.id, near.mean())
