"""Tests of the ``heatmaps`` stage: batching, rows, geometry and moments, and a real run."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import torch

from pipeline.masks import MASKS_SCHEMA, encode_label_map
from pipeline.store import ArtifactError, TableSpec, check_schema, write_table
from stages.heatmaps import FLAG_ABSENT, FLAG_MASK_TOO_SMALL, HEATMAPS_SCHEMA
from stages.heatmaps.run import paired_batches, rows_table
from tests.stages.discover.conftest import FRAME_MODE, TINY_STAGE


def _frames_dir(root, n, h=24, w=40):
    import cv2

    d = root / "frames"
    d.mkdir(parents=True)
    for i in range(n):
        img = np.full((h, w, 3), i, np.uint8)
        cv2.imwrite(str(d / f"{i:05d}.png"), img)
    return d


def _masks(path, n, h=24, w=40, frames=None):
    frames = list(range(n)) if frames is None else frames
    labels = [np.zeros((h, w), np.uint8) for _ in frames]
    write_table(
        path,
        pa.table(
            {
                "video_id": ["v"] * len(frames),
                "frame": pa.array(frames, pa.int32()),
                "height": pa.array([h] * len(frames), pa.int32()),
                "width": pa.array([w] * len(frames), pa.int32()),
                "labels_png": [encode_label_map(lab) for lab in labels],
            }
        ),
        TableSpec(MASKS_SCHEMA),
    )
    return path


def test_paired_batches_stream_in_order(tmp_path):
    video = _frames_dir(tmp_path, 7)
    masks = _masks(tmp_path / "m.parquet", 7)
    batches = list(paired_batches(video, masks, 3))
    assert [b[0].tolist() for b in batches] == [[0, 1, 2], [3, 4, 5], [6]]
    frames, images, labels = batches[1]
    assert images.shape == (3, 24, 40, 3) and labels.shape == (3, 24, 40)
    assert images[:, 0, 0, 0].tolist() == [3, 4, 5]


@pytest.mark.parametrize("n_masks", [5, 9, 6])
def test_paired_batches_reject_a_frame_count_mismatch(tmp_path, n_masks):
    video = _frames_dir(tmp_path, 7)
    masks = _masks(tmp_path / "m.parquet", n_masks)
    with pytest.raises(ArtifactError, match=r"m\.parquet.*(ends after|more rows)"):
        list(paired_batches(video, masks, 3))


def test_paired_batches_reject_wrong_size_or_order(tmp_path):
    video = _frames_dir(tmp_path, 4)
    with pytest.raises(ArtifactError, match=r"frame 0: label map is 30x24, the video frame 40x24"):
        list(paired_batches(video, _masks(tmp_path / "a.parquet", 4, w=30), 2))
    with pytest.raises(ArtifactError, match=r"row for frame 2 where frame 1 was expected"):
        list(paired_batches(video, _masks(tmp_path / "b.parquet", 4, frames=[0, 2, 1, 3]), 4))


def test_rows_table_order_nan_and_flag_for_an_absent_agent():
    b, n, k = 3, 2, 4
    rng = np.random.default_rng(0)
    pred = {c: rng.random((b, n, k)) for c in ("x", "y", "confidence", "var_x", "var_y", "cov_xy")}
    pred["present"] = np.array([[True, True], [True, False], [True, True]])
    pred["agents"] = np.array([1, 2])
    in_mask = np.array([[True, True], [True, True], [True, False]])
    table = rows_table("v", np.array([10, 11, 12]), pred, in_mask)
    check_schema(table, TableSpec(HEATMAPS_SCHEMA), "rows")
    df = table.to_pandas()
    assert len(df) == b * n * k
    assert df[["frame", "agent", "keypoint"]].iloc[:5].values.tolist() == [
        [10, 1, 0],
        [10, 1, 1],
        [10, 1, 2],
        [10, 1, 3],
        [10, 2, 0],
    ]
    gone = (df.frame == 11) & (df.agent == 2)
    # Frame 11's agent 2 has pixels in the label map but no keypoints: its mask was too small.
    assert (df.loc[gone, "flags"] == FLAG_ABSENT | FLAG_MASK_TOO_SMALL).all()
    assert (df.loc[~gone, "flags"] == 0).all()
    for c in ("x", "y", "confidence", "var_x", "var_y", "cov_xy"):
        assert df.loc[gone, c].isna().all() and df.loc[~gone, c].notna().all()
    row = df[(df.frame == 12) & (df.agent == 2) & (df.keypoint == 3)].iloc[0]
    assert row["x"] == pytest.approx(pred["x"][2, 1, 3]) and row["cov_xy"] == pytest.approx(
        pred["cov_xy"][2, 1, 3]
    )


# ---------------------------------------------------------------- geometry and moments
# These go through the discovery stage's own inference path (predict: letterbox or crop,
# mask gating, soft-argmax, inverse geometry), with the model's heatmap head replaced by
# fixed logits, so the expected answers can be worked out by hand.

STRIDE = 4  # heatmaps are at 1/4 of the network input


class FixedHead(torch.nn.Module):
    """Stands in for the keypoint head: the same (K, h, w) logits for every image."""

    def __init__(self, logits):
        super().__init__()
        self.register_buffer("logits", torch.as_tensor(logits, dtype=torch.float32))

    def forward(self, feats):
        return self.logits.expand(feats[0].shape[0], -1, -1, -1)


def _model(size, logits, n_copies, **overrides):
    from dataclasses import asdict

    from stages.discover import DiscoverConfig
    from stages.discover.model import BKinD

    cfg = asdict(
        DiscoverConfig(
            **{**dict(keypoints=len(logits), image_size=size), **FRAME_MODE, **overrides}
        )
    )
    cfg.update(n_copies=n_copies, n_agents=2)
    model = BKinD(cfg).eval()
    model.head = FixedHead(logits)
    return model, cfg


def _gaussian_logits(h, w, mx, my, cov):
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([xx - mx, yy - my], -1)
    inv = np.linalg.inv(np.asarray(cov, float))
    return -0.5 * np.einsum("...i,ij,...j->...", d, inv, d)


def _one_hot_logits(h, w, px, py):
    logits = np.full((h, w), -1e4)
    logits[py, px] = 0.0
    return logits


@pytest.mark.parametrize("frame_w, frame_h", [(200, 120), (90, 150)])
def test_known_peak_and_gaussian_round_trip_to_the_original_frame(frame_w, frame_h):
    from stages.discover.inference import predict

    size = 128
    hm = size // STRIDE
    # The letterbox by hand: scale to fit, centre, pad (rounding the scaled size to pixels).
    s = size / max(frame_w, frame_h)
    nw, nh = round(frame_w * s), round(frame_h * s)
    pad_x, pad_y = (size - nw) // 2, (size - nh) // 2
    sx, sy = nw / frame_w, nh / frame_h

    def to_frame(hx, hy):  # heatmap pixel -> input pixel -> original frame pixel (centres)
        return ((hx + 0.5) * STRIDE - pad_x) / sx - 0.5, ((hy + 0.5) * STRIDE - pad_y) / sy - 0.5

    # Keypoint 0: all mass on one heatmap pixel; keypoint 1: a correlated Gaussian, both well
    # inside the picture (not in the padding, which is outside every mask).
    peak = (hm // 2 + 3, hm // 2 - 2)
    mean = (hm / 2 - 1.3, hm / 2 + 0.6)
    cov_h = np.array([[2.0**2, 1.5], [1.5, 1.5**2]])
    logits = np.stack([_one_hot_logits(hm, hm, *peak), _gaussian_logits(hm, hm, *mean, cov_h)])
    model, cfg = _model(size, logits, n_copies=2)
    frames = np.zeros((2, frame_h, frame_w, 3), np.uint8)
    labels = np.ones((2, frame_h, frame_w), np.uint8)  # agent 1 everywhere, agent 2 absent
    out = predict(model, cfg, frames, labels, n_agents=2)

    assert out["present"].tolist() == [[True, False], [True, False]]
    ex, ey = to_frame(*peak)
    np.testing.assert_allclose(out["x"][:, 0, 0], ex, atol=1e-3)
    np.testing.assert_allclose(out["y"][:, 0, 0], ey, atol=1e-3)
    assert out["var_x"][0, 0, 0] < 1e-3 and out["confidence"][0, 0, 0] == pytest.approx(1.0)
    gx, gy = to_frame(*mean)
    np.testing.assert_allclose([out["x"][0, 0, 1], out["y"][0, 0, 1]], [gx, gy], atol=1e-3)
    # Covariance: the Gaussian's, scaled from heatmap to frame pixels on each axis.
    kx, ky = STRIDE / sx, STRIDE / sy
    np.testing.assert_allclose(out["var_x"][0, 0, 1], cov_h[0, 0] * kx * kx, rtol=1e-3)
    np.testing.assert_allclose(out["var_y"][0, 0, 1], cov_h[1, 1] * ky * ky, rtol=1e-3)
    np.testing.assert_allclose(out["cov_xy"][0, 0, 1], cov_h[0, 1] * kx * ky, rtol=1e-3)
    # Confidence of a Gaussian = its peak value 1 / (2 pi sqrt(det)) (centre between pixels:
    # the largest sampled value is a little lower).
    peak_density = 1 / (2 * np.pi * np.sqrt(np.linalg.det(cov_h)))
    assert 0.8 * peak_density < out["confidence"][0, 0, 1] <= peak_density * 1.001
    assert np.isnan(out["x"][:, 1]).all()


def test_known_peak_round_trip_through_a_rotated_agent_crop():
    import cv2

    from stages.discover.inference import predict

    size, crop = 32, 40.0
    hm = size // STRIDE
    labels = np.zeros((1, 100, 140), np.uint8)
    cv2.ellipse(labels[0], (60, 45), (15, 6), 30, 0, 360, 1, -1)
    cv2.circle(labels[0], (120, 80), 5, 2, -1)
    # The mask's centroid and major-axis angle by hand.
    ys, xs = np.nonzero(labels[0] == 1)
    cx, cy = xs.mean(), ys.mean()
    c = np.cov(np.stack([xs, ys]), bias=True)
    theta = 0.5 * np.arctan2(2 * c[0, 1], c[0, 0] - c[1, 1])
    # Keypoint 0: mass split evenly over the 4 centre pixels -> the crop centre -> the centroid.
    centre = np.full((hm, hm), -1e4)
    centre[hm // 2 - 1 : hm // 2 + 1, hm // 2 - 1 : hm // 2 + 1] = 0.0
    # Keypoint 1: one pixel along the (now horizontal) body axis, slightly above it.
    px, py = hm // 2 + 1, hm // 2 - 1
    model, cfg = _model(
        size,
        np.stack([centre, _one_hot_logits(hm, hm, px, py)]),
        n_copies=1,
        input="crop",
        align="major_axis",
    )
    cfg["crop_size"] = crop
    out = predict(model, cfg, np.zeros((1, 100, 140, 3), np.uint8), labels, n_agents=2)
    assert out["present"].tolist() == [[True, True]]
    np.testing.assert_allclose([out["x"][0, 0, 0], out["y"][0, 0, 0]], [cx, cy], atol=1e-3)
    # Input offset from the crop centre, rotated back by theta and scaled to frame pixels.
    d = np.array([(px + 0.5) * STRIDE - 0.5, (py + 0.5) * STRIDE - 0.5]) - (size - 1) / 2
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    expect = np.array([cx, cy]) + rot @ d * (crop / size)
    np.testing.assert_allclose([out["x"][0, 0, 1], out["y"][0, 0, 1]], expect, atol=1e-3)


# ---------------------------------------------------------------- the real stages, end to end

N_FRAMES, BATCH, K = 30, 8, 3


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    """A tiny synthetic video through the real segment, discover, heatmaps and features stages."""
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset
    from stages.discover import STAGE as DISCOVER
    from stages.features import STAGE as FEATURES
    from stages.heatmaps import STAGE as HEATMAPS
    from stages.segment import STAGE as SEGMENT

    root = tmp_path_factory.mktemp("hm")
    path = make_dataset(root, SynthConfig(frames=N_FRAMES, videos=2, width=96, height=64, seed=3))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["stages"] = {
        "discover": {**TINY_STAGE, "keypoints": K, **FRAME_MODE},
        "heatmaps": {"batch_size": BATCH},
        "features": {"max_gap": 2},
    }
    path.write_text(yaml.safe_dump(data))
    stages = [SEGMENT, DISCOVER, HEATMAPS, FEATURES]
    project = load_project(path, stages=stages)
    manifests = Runner(project, stages=stages).run()
    return project, stages, manifests


def test_heatmaps_stage_end_to_end(pipeline_run):
    import pyarrow.parquet as pq

    from bkind.project import Runner
    from pipeline.store import ROW_GROUP_ROWS, read_table
    from stages.segment import ABSENT

    project, stages, manifests = pipeline_run
    work = project.workdir
    for video in project.videos:
        path = work / "heatmaps" / f"{video.id}.parquet"
        df = read_table(path, TableSpec(HEATMAPS_SCHEMA)).to_pandas()
        assert len(df) == N_FRAMES * project.agents * K
        assert df["frame"].tolist() == sorted(df["frame"].tolist())
        assert set(df["frame"]) == set(range(N_FRAMES)) and set(df["agent"]) == {1, 2}
        assert set(df["keypoint"]) == set(range(K))
        # Streamed in batches and gathered into row groups of at most ROW_GROUP_ROWS rows
        # (pipeline.store.TableWriter): memory does not grow with the video.
        assert pq.ParquetFile(path).num_row_groups == -(-len(df) // ROW_GROUP_ROWS)
        # An agent without a mask in the segment tracks has NaN rows and the flag; the others
        # have finite values near their mask.
        tracks = pd.read_parquet(work / "segment" / f"{video.id}.tracks.parquet")
        merged = df.merge(
            tracks[["frame", "agent", "flags", "x0", "x1", "y0", "y1"]],
            on=["frame", "agent"],
            suffixes=("", "_seg"),
        )
        # (or a mask too small for the 32-px input, flagged as such).
        absent = (merged["flags"] & FLAG_ABSENT) != 0
        too_small = (merged["flags"] & FLAG_MASK_TOO_SMALL) != 0
        assert (absent | ~too_small).all()
        np.testing.assert_array_equal(absent & ~too_small, (merged["flags_seg"] & ABSENT) != 0)
        assert merged.loc[absent, ["x", "y", "confidence", "var_x"]].isna().all().all()
        ok = merged[~absent]
        assert np.isfinite(ok[["x", "y", "confidence", "var_x", "var_y", "cov_xy"]]).all().all()
        cell = STRIDE * max(video_size(video)) / 32 + 1  # one heatmap cell, in frame pixels
        assert (ok["x"] > ok["x0"] - cell).all() and (ok["x"] < ok["x1"] + cell).all()
        assert (ok["y"] > ok["y0"] - cell).all() and (ok["y"] < ok["y1"] + cell).all()
        assert ((ok["confidence"] > 0) & (ok["confidence"] <= 1)).all()
        assert (ok["var_x"] >= 0).all() and (ok["var_y"] >= 0).all()
        features = pd.read_parquet(work / "features" / f"{video.id}.parquet")
        assert features["frame"].tolist() == list(range(N_FRAMES))
    info = next(m for m in manifests if m["stage"] == "heatmaps")["info"]
    assert info["frames"] == N_FRAMES and info["frames_per_second"] > 0
    # Nothing is stale afterwards: the code versions and inputs are stable.
    assert Runner(project, stages=stages).run() == []


def video_size(video):
    from pipeline.video import probe

    info = probe(video.path)
    return info.width, info.height


def test_a_frame_range_runs_through_segment_discover_and_heatmaps(tmp_path):
    """A video that is a frame range of its file (crop mode, the default recipe)."""
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset
    from stages.discover import STAGE as DISCOVER
    from stages.heatmaps import STAGE as HEATMAPS
    from stages.segment import STAGE as SEGMENT

    path = make_dataset(tmp_path, SynthConfig(frames=20, videos=2, width=96, height=64, seed=4))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    video = dict(data["videos"][0], frames=[5, None])
    for key in ("labels", "keypoints_gt", "masks_gt"):
        # The synthetic ground truth numbers the file's frames, not the range's: a run refuses
        # it (its frames 15..19 would lie past the video's end), and these stages do not read it.
        video.pop(key)
    data["videos"] = [video]
    data["stages"] = {"discover": dict(TINY_STAGE)}
    path.write_text(yaml.safe_dump(data))
    stages = [SEGMENT, DISCOVER, HEATMAPS]
    project = load_project(path, stages=stages)
    Runner(project, stages=stages).run()
    vid = project.videos[0].id
    df = pd.read_parquet(project.workdir / "heatmaps" / f"{vid}.parquet")
    assert sorted(df["frame"].unique()) == list(range(15))  # the file's frames 5..19
    tracks = pd.read_parquet(project.workdir / "segment" / f"{vid}.tracks.parquet")
    assert tracks["frame"].max() == 14
    assert Runner(load_project(path, stages=stages), stages=stages).run() == []
