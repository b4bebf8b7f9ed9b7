"""Frame-by-frame segmentation (``tracking: false``): same contract, no identity over time.

Two identical ellipses circle the middle of the frame half an orbit apart, never touching.
The tracker follows each of them; numbering each frame's animals by position (top first)
swaps the slots every time the two pass the same height, which IDF1 shows.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from evaluation.identity import mask_metrics
from pipeline.config import ProjectError
from pipeline.masks import masks_table, read_masks
from stages.segment import ABSENT, TRACKS_SCHEMA
from stages.segment.background import Blob
from stages.segment.framewise import frame_segments
from tests.stages.test_segment import H, W, run_segment, write_frames, write_project


def orbit_world(n_frames: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frames (F, H, W, 3) and label maps of two ellipses on one circle, opposite each other."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 3)
    base = np.clip(160 + 40 * tex, 0, 255)
    frames = np.zeros((n_frames, H, W, 3), np.uint8)
    labels = np.zeros((n_frames, H, W), np.uint8)
    for t in range(n_frames):
        img = base.copy()
        for k in (1, 2):
            phi = 2 * math.pi * t / n_frames + (k - 1) * math.pi
            cx, cy = W / 2 + 40 * math.cos(phi), H / 2 + 40 * math.sin(phi)
            m = np.zeros((H, W), np.uint8)
            # the body lies along the direction of motion (tangent of the circle)
            cv2.ellipse(m, (round(cx), round(cy)), (14, 6), math.degrees(phi) + 90, 0, 360, 1, -1)
            labels[t][m > 0] = k
            img[m > 0] = 70
        img = img + rng.normal(0, 3, (H, W))
        frames[t] = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return frames, labels


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    root = tmp_path_factory.mktemp("orbit")
    frames, labels = orbit_world()
    write_frames(root / "frames", frames)
    gt = root / "gt.masks.parquet"
    pq.write_table(masks_table("v", list(range(len(labels))), list(labels)), gt)
    return root, labels, gt


def test_framewise_keeps_the_contract_and_loses_identities(orbit, tmp_path):
    root, labels, gt = orbit
    videos = {"v": root / "frames"}
    tracked_dir, framewise_dir = tmp_path / "tracked", tmp_path / "framewise"
    tracked_dir.mkdir()
    framewise_dir.mkdir()
    _, tracked = run_segment(write_project(tracked_dir, videos))
    manifest, out = run_segment(write_project(framewise_dir, videos, segment={"tracking": False}))
    assert manifest["info"]["tracking"] is False and "relinks" not in manifest["info"]

    # the contract: one tracks row per frame and slot, the tracks schema, one label map per frame
    tracks = pq.read_table(out / "v.tracks.parquet")
    assert tracks.schema.equals(TRACKS_SCHEMA)
    df = tracks.to_pandas()
    assert len(df) == 2 * len(labels)
    assert df.groupby("frame")["agent"].apply(lambda s: sorted(s) == [1, 2]).all()
    frames, maps = read_masks(out / "v.masks.parquet")
    assert list(frames) == list(range(len(labels)))
    for f, lab in zip(frames, maps, strict=True):
        assert set(np.unique(lab)) <= {0, 1, 2}
        for a in (1, 2):
            row = df[(df.frame == f) & (df.agent == a)].iloc[0]
            assert row["area"] == int((lab == a).sum())
            assert (row["flags"] & ABSENT) == 0  # the animals never touch: both found every frame
    # no heading vote: the heading is the body axis alone, without a head/tail sign
    heading = df["heading"].to_numpy()
    assert np.isfinite(heading).all()
    assert (heading > -math.pi / 2 - 1e-6).all() and (heading <= math.pi / 2 + 1e-6).all()
    assert (df["score"] == 1.0).all()
    assert (out / "v.quality.parquet").is_file()  # the quality summary, as for tracked masks

    # the masks are as good as the tracker's; the identities are not
    fw, tr = (
        mask_metrics(out / "v.masks.parquet", gt, 2),
        mask_metrics(tracked / "v.masks.parquet", gt, 2),
    )
    pixel_iou = [
        max(((lab == a) & (g == b)).sum() / max(1, ((lab == a) | (g == b)).sum()) for b in (1, 2))
        for lab, g in zip(maps, labels, strict=True)
        for a in (1, 2)
    ]
    assert np.mean(pixel_iou) >= 0.9
    assert tr.idf1 >= 0.99, tr.idf1
    assert fw.idf1 < 0.8 * tr.idf1, (fw.idf1, tr.idf1)
    assert fw.id_switches >= 1 and tr.id_switches == 0


def test_a_blob_of_two_animals_is_split_and_slots_follow_raster_order():
    mask = np.zeros((10, 40), bool)
    mask[2:8, 1:39] = True  # one blob of two animals' area, side by side
    small = np.zeros((4, 4), bool)
    small[1:3, 1:3] = True  # a speck: not an animal
    blobs = [Blob(50, 5, mask), Blob(5, 60, small)]
    segs = frame_segments(blobs, 2, animal_area=mask.sum() / 2)
    assert len(segs) == 2 and all(s.merged and s.uncertain for s in segs)
    assert segs[0].cx < segs[1].cx  # same height: left first
    assert sum(s.area for s in segs) == mask.sum()
    # one blob, one animal: the slot stays empty rather than taking the speck
    assert len(frame_segments([blobs[0], blobs[1]], 3, animal_area=float(mask.sum()))) == 1


def test_framewise_is_refused_for_imported_masks(tmp_path):
    from bkind.project import load_project

    videos = {"v": tmp_path / "frames"}
    write_frames(tmp_path / "frames", orbit_world(4)[0])
    path = write_project(tmp_path, videos, segment={"method": "label-png", "tracking": False})
    with pytest.raises(ProjectError, match="tracking: false is for method background"):
        load_project(path)
