"""Importers: masks written in each tool's format from ground truth come back unchanged.

Every round trip writes the ground-truth label maps of the ellipse world in one format
(with the source's own ids, including an id that dies and is re-born under a new number),
imports them, and checks the label maps are identical up to one fixed slot permutation.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from pycocotools import mask as mask_utils

from pipeline.masks import read_masks
from stages.segment import ABSENT, OVERLAP
from stages.segment.importers.base import MaskImportError
from tests.stages.test_segment import ellipse_world, run_segment, write_frames, write_project

N_FRAMES = 16
# Source ids per ground-truth agent; agent 1's object is re-born as id 91234 from frame 8.
REBORN = 8


def source_ids(t: int) -> dict[int, int]:
    return {1: 70005 if t < REBORN else 91234, 2: 300}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("import_world")
    frames, labels = ellipse_world(n_frames=N_FRAMES)
    video = write_frames(root / "frames", frames)
    return root, video, labels


def same_up_to_permutation(imported: np.ndarray, gt: np.ndarray) -> bool:
    perm = {}
    for s in np.unique(imported):
        if s == 0:
            continue
        vals, counts = np.unique(gt[imported == s], return_counts=True)
        perm[int(s)] = int(vals[np.argmax(counts)])
    if len(set(perm.values())) != len(perm):
        return False
    lut = np.zeros(int(imported.max()) + 1, np.int64)
    for s, g in perm.items():
        lut[s] = g
    return bool((lut[imported] == gt).all())


def run_import(root, video, method, source, **segment):
    project = write_project(
        root, {"v": video}, segment={"method": method, "source": str(source), **segment}
    )
    manifest, out = run_segment(project)
    _, maps = read_masks(out / "v.masks.parquet")
    tracks = pq.read_table(out / "v.tracks.parquet").to_pandas()
    return manifest, maps, tracks


def test_deva_rgb_with_pred_json_and_reborn_id(world, tmp_path):
    root, video, labels = world
    ann = tmp_path / "deva" / "Annotations"
    ann.mkdir(parents=True)
    annotations = []
    for t, lab in enumerate(labels):
        rgb = np.zeros(lab.shape + (3,), np.uint8)
        info = []
        for agent, oid in source_ids(t).items():
            m = lab == agent
            rgb[m] = (oid % 256, (oid // 256) % 256, oid // 65536)
            info.append({"id": oid, "category_id": 0, "score": 0.75, "area": int(m.sum())})
        Image.fromarray(rgb, "RGB").save(ann / f"{t:05d}.png")
        annotations.append({"file_name": f"{t:05d}.jpg", "segments_info": info})
    (tmp_path / "deva" / "pred.json").write_text(json.dumps({"annotations": annotations}))
    manifest, maps, tracks = run_import(tmp_path, video, "deva", tmp_path / "deva")
    assert maps.shape == labels.shape
    assert same_up_to_permutation(maps, labels)
    assert manifest["info"]["source_ids"] == 3 and manifest["info"]["chains"] == 2
    assert np.allclose(tracks["score"], 0.75)
    assert (tracks["flags"] & ABSENT).sum() == 0


def test_deva_l_mode_and_category_filter(world, tmp_path):
    root, video, labels = world
    ann = tmp_path / "deva" / "Annotations" / "v"  # DEVA's per-video sub-folder
    ann.mkdir(parents=True)
    annotations = []
    for t, lab in enumerate(labels):
        img = np.zeros(lab.shape, np.uint8)
        img[lab == 1] = 3
        img[lab == 2] = 7
        img[:4, :4] = 9  # an object of another category
        Image.fromarray(img, "L").save(ann / f"frame{t:04d}.png")
        annotations.append(
            {
                "file_name": f"frame{t:04d}.jpg",
                "segments_info": [
                    {"id": 3, "category_id": 1, "score": 0.9},
                    {"id": 7, "category_id": 1, "score": 0.8},
                    {"id": 9, "category_id": 2, "score": 0.99},
                ],
            }
        )
    (tmp_path / "deva" / "pred.json").write_text(json.dumps({"annotations": annotations}))
    _, maps, _ = run_import(tmp_path, video, "deva", tmp_path / "deva", categories=[1])
    assert same_up_to_permutation(maps, labels)


def test_sam2_palette_pngs(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "sam2"
    folder.mkdir()
    palette = [0, 0, 0, 255, 0, 0, 0, 255, 0] + [0] * (256 * 3 - 9)
    for t, lab in enumerate(labels):
        im = Image.fromarray(lab.astype(np.uint8), "P")
        im.putpalette(palette)
        im.save(folder / f"{t:05d}.png")
    _, maps, _ = run_import(tmp_path, video, "sam2", folder)
    assert same_up_to_permutation(maps, labels)


def test_sam2_per_object_folders_with_overlap(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "sam2"
    for oid in (1, 2):
        (folder / f"{oid:03d}").mkdir(parents=True)
    for t, lab in enumerate(labels):
        for oid in (1, 2):
            m = (lab == oid).astype(np.uint8)
            if t == 5 and oid == 2:
                m[lab == 1] = 1  # object 2 claims agent 1's pixels in frame 5
            Image.fromarray(m, "L").save(folder / f"{oid:03d}" / f"{t:05d}.png")
    _, maps, tracks = run_import(tmp_path, video, "sam2", folder)
    keep = [t for t in range(N_FRAMES) if t != 5]
    assert same_up_to_permutation(maps[keep], labels[keep])
    flagged = tracks[(tracks["flags"] & OVERLAP) > 0]
    assert set(flagged.frame) == {5} and len(flagged) == 2
    # contested pixels go to one agent only
    assert ((maps[5] > 0) == (labels[5] > 0)).all()


def _rle(mask: np.ndarray) -> dict:
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": list(r["size"]), "counts": r["counts"].decode()}


def test_coco_rle_json(world, tmp_path):
    root, video, labels = world
    anns = []
    for t, lab in enumerate(labels):
        for agent, oid in source_ids(t).items():
            anns.append(
                {
                    "image_id": t,
                    "track_id": oid,
                    "category_id": 1,
                    "score": 0.5,
                    "segmentation": _rle(lab == agent),
                }
            )
        anns.append(
            {
                "image_id": t,
                "track_id": 5,
                "category_id": 2,
                "segmentation": _rle(
                    np.pad(np.ones((3, 3)), ((0, lab.shape[0] - 3), (0, lab.shape[1] - 3))) > 0
                ),
            }
        )
    path = tmp_path / "v.json"
    path.write_text(json.dumps(anns))
    _, maps, tracks = run_import(tmp_path, video, "coco-rle", path, categories=[1])
    assert same_up_to_permutation(maps, labels)
    assert np.allclose(tracks["score"], 0.5)


def test_youtube_vis_and_images_mapping(world, tmp_path):
    root, video, labels = world
    entries = [
        {
            "id": agent,
            "score": 1.0,
            "category_id": 1,
            "segmentations": [_rle(lab == agent) for lab in labels],
        }
        for agent in (1, 2)
    ]
    path = tmp_path / "ytvis.json"
    path.write_text(json.dumps(entries))
    _, maps, _ = run_import(tmp_path, video, "coco-rle", path)
    assert same_up_to_permutation(maps, labels)
    # COCO dict with 'images' giving each image its frame (image ids are not frame numbers)
    images = [{"id": 1000 + t, "file_name": f"img_{t + 1:03d}.jpg"} for t in range(N_FRAMES)]
    anns = [
        {"image_id": 1000 + t, "instance_id": agent, "segmentation": _rle(lab == agent)}
        for t, lab in enumerate(labels)
        for agent in (1, 2)
    ]
    path = tmp_path / "coco.json"
    path.write_text(json.dumps({"images": images, "annotations": anns}))
    _, maps, _ = run_import(tmp_path, video, "coco-rle", path, first_index=1)
    assert same_up_to_permutation(maps, labels)


def test_mots_txt(world, tmp_path):
    root, video, labels = world
    lines = []
    for t, lab in enumerate(labels):
        for agent in (1, 2):
            r = _rle(lab == agent)
            lines.append(f"{t + 1} {2000 + agent} 2 {r['size'][0]} {r['size'][1]} {r['counts']}")
    path = tmp_path / "v.txt"
    path.write_text("\n".join(lines) + "\n")
    _, maps, _ = run_import(tmp_path, video, "coco-rle", path, first_index=1)
    assert same_up_to_permutation(maps, labels)


def test_label_png_16_bit(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "labels"
    folder.mkdir()
    for t, lab in enumerate(labels):
        cv2.imwrite(str(folder / f"{t:06d}.png"), (lab.astype(np.uint16) * 1000))
    _, maps, _ = run_import(tmp_path, video, "label-png", folder)
    assert same_up_to_permutation(maps, labels)


def test_missing_frames_are_named(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "labels"
    folder.mkdir()
    for t, lab in enumerate(labels):
        if t not in (3, 4, 5, 11):
            cv2.imwrite(str(folder / f"{t:05d}.png"), lab)
    with pytest.raises(MaskImportError, match=r"4 of 16 frames: 3-5, 11"):
        run_import(tmp_path, video, "label-png", folder)


def test_mask_size_must_match_frames(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "labels"
    folder.mkdir()
    for t, lab in enumerate(labels):
        cv2.imwrite(str(folder / f"{t:05d}.png"), lab[:, :-2] if t == 6 else lab)
    with pytest.raises(MaskImportError, match=r"00006\.png.*frame 6 is 158x128.*160x128"):
        run_import(tmp_path, video, "label-png", folder)


def test_colour_label_png_and_empty_source_are_errors(world, tmp_path):
    root, video, labels = world
    folder = tmp_path / "labels"
    folder.mkdir()
    for t in range(N_FRAMES):
        cv2.imwrite(str(folder / f"{t:05d}.png"), np.zeros(labels.shape[1:] + (3,), np.uint8))
    with pytest.raises(MaskImportError, match="colour"):
        run_import(tmp_path, video, "label-png", folder)
    (tmp_path / "empty").mkdir()
    for t in range(N_FRAMES):
        cv2.imwrite(str(tmp_path / "empty" / f"{t:05d}.png"), np.zeros(labels.shape[1:], np.uint8))
    with pytest.raises(MaskImportError, match="no object"):
        run_import(tmp_path, video, "label-png", tmp_path / "empty")


def test_masks_beyond_the_end_of_the_video_are_an_error(world, tmp_path):
    _, _, labels = world
    frames, _ = ellipse_world(n_frames=N_FRAMES)
    short = write_frames(tmp_path / "short", frames[:12])  # the video lost its last 4 frames
    folder = tmp_path / "labels"
    folder.mkdir()
    for t, lab in enumerate(labels):
        cv2.imwrite(str(folder / f"{t:05d}.png"), lab)
    with pytest.raises(MaskImportError, match=r"frames 12-15 outside the video's 12 frames"):
        run_import(tmp_path, short, "label-png", folder)
