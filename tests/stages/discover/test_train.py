"""Trainer and inference API: learning, both maskings, exact resume, safe checkpoints, predict."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.discover.checkpoint import load_checkpoint, model_file
from stages.discover.data import VideoSource, build_training_data
from stages.discover.inference import load_model, predict
from stages.discover.train import train
from tests.stages.discover.conftest import (
    Interrupted,
    interrupt_at,
    render_ellipses,
    tiny_config,
)


def _data(ellipse_video, cfg):
    video, masks = ellipse_video
    data = build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)
    data.fingerprint = "ellipses"
    return data


def test_a_few_hundred_steps_lower_the_loss(ellipse_video, tmp_path):
    cfg = tiny_config(epochs=2, steps_per_epoch=100, curriculum_epoch=5, lr=3e-3)
    result = train(_data(ellipse_video, cfg), cfg, tmp_path, plots=False)
    loss = result.history["reconstruction"].to_numpy()
    assert len(loss) == 200 and np.isfinite(loss).all()
    assert loss[-30:].mean() < 0.6 * loss[:10].mean()


@pytest.mark.parametrize(
    ("masking", "input_", "gate"),
    [
        ("none", "frame", "logits"),
        ("per_agent", "frame", "multiply"),
        ("per_agent", "crop", "logits"),
    ],
)
def test_each_variant_trains_and_predicts_in_frame_pixels(
    ellipse_video, tmp_path, masking, input_, gate
):
    cfg = tiny_config(
        masking=masking,
        input=input_,
        gate=gate,
        align="major_axis",
        epochs=2,
        steps_per_epoch=8,
        decoder_gaussians="per_agent" if gate == "multiply" else "summed",
    )
    data = _data(ellipse_video, cfg)
    result = train(data, cfg, tmp_path)
    assert np.isfinite(result.history["loss"]).all()
    assert result.history["separation"].iloc[-1] > 0  # curriculum on from epoch 0
    assert (tmp_path / "loss.png").is_file() and (tmp_path / "overlays" / "epoch_002.png").is_file()
    torch.save(model_file(result), tmp_path / "model.pt")
    model, config = load_model(tmp_path / "model.pt")
    frames, labels = render_ellipses(4, 64, absent=((2, 2),))
    out = predict(model, config, frames, labels, n_agents=2)
    n = 1 if masking == "none" else 2
    assert out["x"].shape == (4, n, 3) and out["present"].shape == (4, n)
    assert list(out["agents"]) == ([0] if masking == "none" else [1, 2])
    ok = out["present"]
    assert np.isfinite(out["x"][ok]).all() and (out["var_x"][ok] > 0).all()
    assert (out["x"][ok] > -1).all() and (out["x"][ok] < 64).all()
    if masking == "per_agent":
        assert not ok[2, 1] and np.isnan(out["x"][2, 1]).all() and ok[2, 0]
    if masking == "per_agent" and gate == "logits" and input_ == "frame":
        # gated keypoints lie in (a heatmap cell touching) their own agent's mask
        for i, a in zip(*np.nonzero(ok), strict=True):
            ys, xs = np.nonzero(labels[i] == a + 1)
            d = np.hypot(
                out["x"][i, a][:, None] - xs[None], out["y"][i, a][:, None] - ys[None]
            ).min(1)
            assert (d < 6).all()


def test_resume_after_interruption_ends_where_an_uninterrupted_run_ends(ellipse_video, tmp_path):
    cfg = tiny_config(
        epochs=2,
        steps_per_epoch=6,
        checkpoint_every=4,
        dropout=0.2,
        augment_flip=True,
        augment_rotate=20.0,
        augment_brightness=0.2,
        curriculum_epoch=1,
    )
    data = _data(ellipse_video, cfg)
    full = train(data, cfg, tmp_path / "a", plots=False)

    with pytest.raises(Interrupted):
        train(data, cfg, tmp_path / "b", on_step=interrupt_at(9), plots=False)
    ck = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")  # weights_only=True
    assert ck["step"] == 8
    resumed = train(data, cfg, tmp_path / "b", plots=False)
    assert list(resumed.history["step"]) == list(range(1, 13))
    # bitwise on CPU: same weights, buffers and loss trajectory
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert np.array_equal(full.history["loss"].to_numpy(), resumed.history["loss"].to_numpy())


def test_checkpoint_of_other_settings_is_not_resumed(ellipse_video, tmp_path):
    cfg = tiny_config(steps_per_epoch=4)
    data = _data(ellipse_video, cfg)
    train(data, cfg, tmp_path, plots=False)
    other = tiny_config(steps_per_epoch=4, lr=1e-3)
    result = train(data, other, tmp_path, plots=False)
    assert list(result.history["step"]) == [1, 2, 3, 4]  # started afresh
    more = tiny_config(steps_per_epoch=4, lr=1e-3, epochs=2)  # constant rate: continues
    result = train(data, more, tmp_path, plots=False)
    assert list(result.history["step"]) == list(range(1, 9))


def test_model_file_loads_with_weights_only_and_rejects_other_files(ellipse_video, tmp_path):
    cfg = tiny_config(steps_per_epoch=2)
    result = train(_data(ellipse_video, cfg), cfg, tmp_path, plots=False)
    torch.save(model_file(result), tmp_path / "model.pt")
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ck["config"]["keypoints"] == 3 and ck["meta"]["recon_loss"] == "mse"
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a discovery model"):
        load_model(tmp_path / "other.pt")


class _IntensityEncoder(torch.nn.Module):
    channels = [3, 3, 3, 3]

    def forward(self, x):
        return [x, x, x, x]


class _IntensityHead(torch.nn.Module):
    """Heatmap logits = log of the pooled brightness: the soft-argmax is the brightness centroid."""

    def forward(self, feats):
        gray = feats[0].mean(1, keepdim=True) * 0.226 + 0.449  # undo the ImageNet normalisation
        pooled = torch.nn.functional.avg_pool2d(gray.clamp(min=0), 4)
        return torch.log(pooled + 1e-9).expand(-1, 3, -1, -1)


@pytest.mark.parametrize("input_", ["frame", "crop"])
def test_predict_maps_keypoints_and_covariances_back_to_frame_pixels(
    ellipse_video, tmp_path, input_
):
    cfg = tiny_config(
        input=input_, align="major_axis", image_size=64, crop_size=90.0, steps_per_epoch=1
    )
    result = train(_data(ellipse_video, cfg), cfg, tmp_path, plots=False)
    torch.save(model_file(result), tmp_path / "model.pt")
    model, config = load_model(tmp_path / "model.pt")
    model.encoder, model.head = _IntensityEncoder(), _IntensityHead()
    h, w = 120, 200
    yy, xx = np.mgrid[0:h, 0:w]
    c, theta = np.array([120.0, 55.0]), 0.6
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    cov = rot @ np.diag([9.0**2, 4.0**2]) @ rot.T
    d = np.stack([xx - c[0], yy - c[1]], -1)
    blob = np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d))
    frame = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2)[None]
    labels = (blob > 0.001).astype(np.uint8)[None]  # agent 1: the whole blob
    out = predict(model, config, frame, labels, n_agents=1)
    assert out["present"][0, 0]
    assert np.allclose(out["x"][0, 0], c[0], atol=0.6) and np.allclose(
        out["y"][0, 0], c[1], atol=0.6
    )
    got = np.array(
        [
            [out["var_x"][0, 0, 0], out["cov_xy"][0, 0, 0]],
            [out["cov_xy"][0, 0, 0], out["var_y"][0, 0, 0]],
        ]
    )
    # the heatmap grid adds the variance of a uniform cell (4 input pixels wide) on each axis
    scale = (64 / 200) if input_ == "frame" else 64 / 90.0
    expected = cov + np.eye(2) * (4**2 / 12) / scale**2
    assert np.allclose(got, expected, rtol=0.1, atol=1.5)
