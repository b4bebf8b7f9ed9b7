"""Reconstruction targets: ``image`` (frame t+T itself) and ``image_bbox`` (inside the boxes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import ProjectError, config_from_dict
from stages.discover import DiscoverConfig
from stages.discover.checkpoint import model_file
from stages.discover.data import PairDataset, VideoSource, build_training_data
from stages.discover.inference import load_model, predict
from stages.discover.losses import cs_target, dilate
from stages.discover.train import agent_boxes, prepare_batch, train
from tests.stages.discover.conftest import render_ellipses, tiny_config


def _data(ellipse_video, cfg):
    video, masks = ellipse_video
    data = build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)
    data.fingerprint = "ellipses"
    return data


def test_image_target_trains_and_its_loss_falls(ellipse_video, tmp_path):
    cfg = tiny_config(target="image", epochs=1, steps_per_epoch=40, curriculum_epoch=5)
    result = train(_data(ellipse_video, cfg), cfg, tmp_path, plots=False)
    loss = result.history["reconstruction"].to_numpy()
    assert len(loss) == 40 and np.isfinite(loss).all()
    assert loss[-10:].mean() < 0.5 * loss[:5].mean(), loss
    # the decoder paints the three channels of the frame; the model reloads and predicts
    torch.save(model_file(result), tmp_path / "model.pt")
    model, config = load_model(tmp_path / "model.pt")
    assert config["target"] == "image" and model.decoder.out.out_channels == 3
    frames, labels = render_ellipses(2, 64)
    out = predict(model, config, frames, labels, n_agents=2)
    assert np.isfinite(out["x"][out["present"]]).all()


def _batch(ellipse_video, **kw):
    cfg = tiny_config(align="major_axis", **kw)
    data = _data(ellipse_video, cfg)
    dataset = PairDataset(data, cfg)
    raw = torch.utils.data.default_collate([dataset[(0, i, i)] for i in range(4)])
    return cfg, prepare_batch(raw, cfg, data, "cpu"), raw


@pytest.mark.parametrize("input_", ["frame", "crop"])
def test_each_target_is_what_it_says(ellipse_video, input_):
    _, structure, raw = _batch(ellipse_video, input=input_, target_scale=0.5)
    img_u = raw["img_u"].float() / 255.0
    small_u = torch.nn.functional.avg_pool2d(img_u, 2)
    small_t = torch.nn.functional.avg_pool2d(raw["img_t"].float() / 255.0, 2)
    assert torch.equal(structure.target, cs_target(small_t, small_u))
    _, image, _ = _batch(ellipse_video, input=input_, target="image", target_scale=0.5)
    assert image.target.shape[1] == 3 and torch.equal(image.target, small_u)
    assert image.region is None  # the whole image is reconstructed
    cfg, boxed, _ = _batch(ellipse_video, input=input_, target="image_bbox", target_scale=0.5)
    assert torch.equal(boxed.target, small_u)
    # the region is the union of the agents' boxes in frame t+T, dilated, at the target's scale
    lab_u = raw["lab_u"].numpy()
    boxes = np.zeros(lab_u.shape, np.float32)
    for b, lab in enumerate(lab_u):
        for a in [1] if input_ == "crop" else [1, 2]:
            ys, xs = np.nonzero(lab == a if input_ == "frame" else lab > 0)
            if len(ys):
                boxes[b, ys.min() : ys.max() + 1, xs.min() : xs.max() + 1] = 1
    grown = dilate(torch.from_numpy(boxes)[:, None], cfg.region_dilate)
    assert torch.equal(boxed.region, torch.nn.functional.max_pool2d(grown, 2))
    assert 0 < boxed.region.mean() < 1


def test_agent_boxes_fill_each_masks_bounding_box():
    m = torch.zeros(1, 2, 8, 8, dtype=torch.bool)
    m[0, 0, 1, 1:6] = True  # an L: a row and a column
    m[0, 0, 1:5, 1] = True
    m[0, 1, 6, 6] = True
    box = agent_boxes(m)
    assert box[0, 0, 1:5, 1:6].all() and box[0, 0].sum() == 20
    assert box[0, 1, 6, 6] and box[0, 1].sum() == 1


def test_image_bbox_needs_its_own_region():
    with pytest.raises(ProjectError, match="target_region"):
        config_from_dict(
            DiscoverConfig, {"target": "image_bbox", "target_region": "frame"}, "stages.discover"
        )
