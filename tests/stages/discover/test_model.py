"""Gating, soft-argmax and losses of the discovery model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stages.discover import DiscoverConfig
from stages.discover.losses import (
    cs_target,
    equivariance_loss,
    reconstruction_loss,
    resolve_recon_loss,
    rotate_images,
    rotate_points,
    separation_loss,
)
from stages.discover.model import (
    BKinD,
    WeightsError,
    gate_heatmaps,
    imagenet_weights_path,
    soft_argmax,
)
from tests.stages.discover.conftest import FRAME_MODE  # noqa: E402


def _model(**kw) -> BKinD:
    cfg = DiscoverConfig(**{**dict(keypoints=3, image_size=32, width=0.0625), **FRAME_MODE, **kw})
    torch.manual_seed(0)
    return BKinD({**dataclasses.asdict(cfg), "n_copies": 2})


def _disc_masks(b: int, s: int) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
    m = torch.zeros(b, 2, s, s, dtype=torch.bool)
    for i in range(b):
        m[i, 0] = (xx - s / 4 - i) ** 2 + (yy - s / 3) ** 2 < (s / 6) ** 2
        m[i, 1] = (xx - 0.7 * s) ** 2 + (yy - 0.6 * s - i) ** 2 < (s / 5) ** 2
    return m


def test_logit_gating_leaves_no_mass_outside_the_mask():
    torch.manual_seed(0)
    raw = torch.randn(3, 4, 16, 16) * 5
    masks = _disc_masks(3, 16)
    logits, present = gate_heatmaps(raw, masks, "logits")
    prob, mu, _, _ = soft_argmax(logits)
    inside = masks[:, :, None].expand_as(prob)
    assert present.all()
    assert prob[~inside].sum().item() == 0.0
    assert torch.allclose(prob.sum((-2, -1)), torch.ones(3, 2, 4))
    # The multiplied gate of the paper keeps mass outside (a zero logit is not -inf).
    prob_mul = soft_argmax(gate_heatmaps(raw, masks, "multiply")[0])[0]
    assert prob_mul[~inside].sum().item() > 0.1


def test_model_keypoints_stay_inside_each_agents_mask():
    model = _model(gate="logits").eval()
    masks = _disc_masks(2, 32)
    _, kp = model.keypoints(torch.rand(2, 3, 32, 32), masks)
    pooled = F.max_pool2d(masks.float(), 4) > 0.5
    outside = ~pooled[:, :, None].expand_as(kp.prob)
    assert kp.mu.shape == (2, 2, 3, 2)
    assert kp.prob[outside].sum().item() == 0.0


def test_empty_mask_gives_no_nan_and_is_left_out():
    model = _model(gate="logits")
    masks = _disc_masks(2, 32)
    masks[1, 1] = False  # agent 2 absent from the second pair's first frame
    x = torch.rand(2, 3, 32, 32)
    recon, kp_t, kp_u = model(x, x.flip(-1), masks, masks)
    assert not kp_t.present[1, 1] and kp_t.present[0, 1]
    target = cs_target(x, x.flip(-1))
    loss = (
        reconstruction_loss(recon, target, None)
        + separation_loss(kp_t.mu, kp_t.present, 0.08)
        + equivariance_loss(kp_t.mu, kp_u.mu, 1, kp_t.present, kp_u.present)
    )
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # all agents absent: the keypoint losses are zero, still finite
    none = torch.zeros(2, 2, dtype=torch.bool)
    assert separation_loss(kp_t.mu, none, 0.08).item() == 0.0


def test_rotate_points_matches_rot90_of_an_image():
    s = 32
    img = torch.zeros(1, 1, s, s)
    img[0, 0, 5, 20] = 1.0  # row 5, column 20
    _, mu, _, _ = soft_argmax(torch.log(img + 1e-12))
    for k in (1, 2, 3):
        _, mu_r, _, _ = soft_argmax(torch.log(rotate_images(img, k) + 1e-12))
        assert torch.allclose(mu_r, rotate_points(mu, k), atol=1e-5)


def _toy_keypoints(images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """An exactly rotation-equivariant detector: soft-argmax of gated, pooled image intensity."""
    raw = F.avg_pool2d(images.mean(1, keepdim=True), 4).expand(-1, 3, -1, -1) * 10
    raw = raw * torch.tensor([1.0, 2.0, 3.0])[None, :, None, None]
    logits, _ = gate_heatmaps(raw, F.max_pool2d(masks.float(), 4) > 0.5, "logits")
    return soft_argmax(logits)[1]


def test_equivariance_loss_is_zero_for_an_equivariant_detector():
    torch.manual_seed(1)
    images, masks = torch.rand(2, 3, 32, 32), _disc_masks(2, 32)
    present = torch.ones(2, 2, dtype=torch.bool)
    mu = _toy_keypoints(images, masks)
    for k in (1, 2, 3):
        mu_r = _toy_keypoints(rotate_images(images, k), rotate_images(masks, k))
        assert equivariance_loss(mu_r, mu, k, present, present).item() < 1e-10
        # a detector that ignores the rotation is penalised
        assert equivariance_loss(mu, mu, k, present, present).item() > 1e-3


def test_separation_loss_falls_with_distance():
    present = torch.ones(1, 1, dtype=torch.bool)
    close = torch.tensor([[[[0.0, 0.0], [0.01, 0.0], [0.0, 0.02]]]])
    far = torch.tensor([[[[-0.8, 0.0], [0.8, 0.0], [0.0, 0.8]]]])
    assert separation_loss(close, present, 0.08) > 0.9
    assert separation_loss(far, present, 0.08) < 1e-6


def test_cs_target_is_zero_for_identical_frames_and_positive_for_changes():
    x = torch.rand(1, 3, 32, 32)
    assert cs_target(x, x).abs().max().item() < 1e-5
    y = x.clone()
    y[..., 10:20, 10:20] = torch.rand(1, 3, 10, 10)
    t = cs_target(x, y)
    assert t.shape == (1, 1, 32, 32)
    assert t[..., 12:18, 12:18].mean() > 0.3 and t[..., :3, :3].mean() < 0.05


def test_missing_pretrained_weights_give_clear_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(WeightsError, match="never downloads"):
        imagenet_weights_path("resnet18")
    with pytest.raises(WeightsError, match="never downloads"):
        resolve_recon_loss("perceptual", None)
    assert resolve_recon_loss("auto", None) == ("mse", None)
    with pytest.raises(WeightsError, match="does not exist"):
        _model(backbone="resnet18", weights=str(tmp_path / "nope.pth"))


def test_resnet_weights_from_a_state_dict_file(tmp_path):
    import torchvision

    torch.manual_seed(3)
    net = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(net.state_dict(), path)
    model = _model(backbone="resnet18", weights=str(path))
    assert torch.equal(model.encoder.stem[0].weight, net.conv1.weight)


def test_forward_shapes_for_target_scale():
    model = _model(target_scale=0.5)
    masks = _disc_masks(2, 32)
    recon, kp_t, _ = model(torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32), masks, masks)
    assert recon.shape == (2, 1, 16, 16)
    assert np.isfinite(kp_t.cov.detach().numpy()).all()


def test_config_errors_name_the_key():
    from pipeline.config import ProjectError, config_from_dict

    cfg = config_from_dict(
        DiscoverConfig, {"frame_gap": [3, 6], "masking": "none"}, "p.yaml: stages.discover"
    )
    assert cfg.gaps() == (3, 6)
    for bad, key in [
        ({"image_size": 100}, "image_size"),
        ({"masking": "all"}, "masking"),
        ({"target_scale": 0.3}, "target_scale"),
        ({"keypoint": 4}, "keypoint"),
        ({"backbone": "small", "weights": "imagenet"}, "weights"),
    ]:
        with pytest.raises(ProjectError, match=key):
            config_from_dict(DiscoverConfig, bad, "p.yaml: stages.discover")


def test_per_agent_and_summed_decoder_gaussians_shapes():
    masks = _disc_masks(2, 32)
    x = torch.rand(2, 3, 32, 32)
    for mode, channels in (("per_agent", 2 * 3 * 2), ("summed", 2 * 3)):
        model = _model(decoder_gaussians=mode)
        first = model.decoder.blocks[-1].body[0][0]
        assert first.in_channels == 8 + channels
        recon, _, _ = model(x, x, masks, masks)
        assert recon.shape == (2, 1, 32, 32)
