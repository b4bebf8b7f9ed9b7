"""The B-KinD-multi keypoint discovery model, in one readable file.

Data flow for a frame pair (I_t, I_t+T), both (B, 3, S, S) in [0, 1], and agent masks
(B, N, S, S)::

    encoder(I_t), encoder(I_t+T)        ResNet-18/34/50 or a small conv net: features at strides 4..32
    head(features) -> raw heatmaps      GlobalNet-style top-down pyramid: (B, K, S/4, S/4)
    gate(raw, mask of agent n)          K heatmaps copied N times, copy n gated by agent n's mask
    softmax + soft-argmax               K x N keypoints (mean, covariance, confidence) per frame
    Gaussians at 5 scales               2 K N channels: keypoints of both frames (2 K if summed)
    decoder(appearance of I_t, Gaussians at every scale)  ->  predicted 1 - cs(I_t, I_t+T)

``masking: none`` (the B-KinD baseline) is the same network with one ungated copy (N = 1).

Coordinates inside the model are normalised to [-1, 1] with pixel centres at
``(i + 0.5) / n * 2 - 1`` (the ``align_corners=False`` convention), so an input pixel coordinate
``x`` (pixel centres at integers) is ``(x + 0.5) / S * 2 - 1`` at every resolution.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.errors import BkindError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HEATMAP_STRIDE = 4


class WeightsError(BkindError, FileNotFoundError):
    """Requested pretrained weights are not available locally."""


# ----------------------------------------------------------------------------- encoders


def _conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class SmallEncoder(nn.Module):
    """A plain conv net for CPUs: feature maps at strides 4, 8, 16 and 32."""

    def __init__(self, width: float):
        super().__init__()
        chans = [max(8, round(c * width)) for c in (64, 128, 256, 512)]
        self.channels = chans
        self.stem = nn.Sequential(
            _conv_bn(3, chans[0] // 2, 2), _conv_bn(chans[0] // 2, chans[0], 2)
        )
        self.stages = nn.ModuleList()
        cin = chans[0]
        for i, c in enumerate(chans):
            self.stages.append(nn.Sequential(_conv_bn(cin, c, 1 if i == 0 else 2), _conv_bn(c, c)))
            cin = c

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


def imagenet_weights_path(arch: str) -> Path:
    """Path of torchvision's cached ImageNet weights of ``arch``; raises :class:`WeightsError`.

    Never downloads: the file must already be in ``torch.hub.get_dir()/checkpoints``.
    """
    from torchvision.models import get_model_weights

    enum = get_model_weights(arch)
    names = [os.path.basename(w.url) for w in enum]
    folder = Path(torch.hub.get_dir()) / "checkpoints"
    for name in names:
        if (folder / name).is_file():
            return folder / name
    raise WeightsError(
        f"weights: imagenet: no cached ImageNet weights for {arch} in {folder} (looked for "
        f"{', '.join(names)}); this tool never downloads them. Copy the file there, give a "
        "state_dict path as `weights`, or use `weights: none`"
    )


def load_state_dict_file(path: str | Path, what: str) -> dict[str, torch.Tensor]:
    """Load a state_dict file safely (``weights_only=True``), naming the file on failure."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise WeightsError(f"{what}: weights file {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or unsafe files
        raise WeightsError(f"{what}: {path} is not a loadable state_dict ({exc})") from exc
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise WeightsError(f"{what}: {path} does not contain a state_dict")
    return state


class ResNetEncoder(nn.Module):
    """A torchvision ResNet without its classifier: outputs of layer1..layer4."""

    def __init__(self, arch: str, weights: str):
        super().__init__()
        import torchvision

        net = getattr(torchvision.models, arch)(weights=None)
        if weights != "none":
            path = imagenet_weights_path(arch) if weights == "imagenet" else Path(weights)
            state = load_state_dict_file(path, "weights")
            state = {k: v for k, v in state.items() if not k.startswith("fc.")}
            missing, unexpected = net.load_state_dict(state, strict=False)
            if [k for k in missing if not k.startswith("fc.")] or unexpected:
                raise WeightsError(
                    f"weights: {path} does not fit {arch} (missing {missing[:3]}, "
                    f"unexpected {unexpected[:3]})"
                )
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.stages = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
        expansion = 4 if arch == "resnet50" else 1
        self.channels = [c * expansion for c in (64, 128, 256, 512)]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


# ----------------------------------------------------------------------------- keypoint head


class KeypointHead(nn.Module):
    """GlobalNet-style top-down pyramid: C2..C5 -> K raw heatmaps at stride 4."""

    def __init__(self, in_channels: list[int], d: int, k: int):
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, d, 1) for c in in_channels])
        self.smooth = _conv_bn(d, d)
        self.out = nn.Conv2d(d, k, 1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.lateral[-1](feats[-1])
        for lat, f in zip(self.lateral[-2::-1], feats[-2::-1], strict=True):
            x = lat(f) + F.interpolate(x, size=f.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.smooth(x))


# ----------------------------------------------------------------------------- gating, soft-argmax


class Keypoints(NamedTuple):
    """Keypoints of a batch, N agent copies, K keypoints each (normalised coordinates)."""

    mu: torch.Tensor  # (B, N, K, 2) x, y in [-1, 1]
    cov: torch.Tensor  # (B, N, K, 2, 2)
    confidence: torch.Tensor  # (B, N, K) maximum of the normalised heatmap
    present: torch.Tensor  # (B, N) bool: the agent's mask is not empty
    prob: torch.Tensor  # (B, N, K, h, w) normalised heatmaps


def gate_heatmaps(
    raw: torch.Tensor, masks: torch.Tensor | None, mode: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Copy K raw heatmaps once per agent and gate copy n by agent n's mask.

    Parameters
    ----------
    raw
        (B, K, h, w) raw heatmaps.
    masks
        (B, N, h, w) bool masks at heatmap resolution, or ``None`` (one ungated copy).
    mode
        ``logits``: minus infinity outside the mask; ``multiply``: raw heatmap times the mask.

    Returns
    -------
    (B, N, K, h, w) logits and (B, N) bool ``present``. An agent with an empty mask gets an
    ungated copy (so the softmax stays finite) and ``present = False``: callers leave it out.
    """
    if masks is None:
        return raw[:, None], torch.ones(raw.shape[0], 1, dtype=torch.bool, device=raw.device)
    present = masks.flatten(2).any(-1)
    m = (masks | ~present[..., None, None])[:, :, None]  # (B, N, 1, h, w)
    x = raw[:, None]
    if mode == "logits":
        return x.masked_fill(~m, float("-inf")), present
    if mode == "multiply":
        return x * m.to(x.dtype), present
    raise ValueError(f"gate: unknown mode {mode!r} (multiply or logits)")


def grid(n: int, device: torch.device | str) -> torch.Tensor:
    """Normalised coordinates of the ``n`` pixel centres of an axis."""
    return (torch.arange(n, device=device, dtype=torch.float32) + 0.5) / n * 2 - 1


def soft_argmax(
    logits: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Spatial softmax and its moments.

    Parameters
    ----------
    logits
        (..., h, w), computed in float32.

    Returns
    -------
    prob (..., h, w), mu (..., 2) as (x, y), cov (..., 2, 2), confidence (...,) = max of prob.
    """
    h, w = logits.shape[-2:]
    prob = torch.softmax(logits.float().flatten(-2), dim=-1).view(logits.shape)
    gy, gx = grid(h, logits.device), grid(w, logits.device)
    px, py = prob.sum(-2), prob.sum(-1)  # marginals over x (..., w) and y (..., h)
    mx, my = (px * gx).sum(-1), (py * gy).sum(-1)
    dx, dy = gx - mx[..., None], gy - my[..., None]
    vxx = (px * dx**2).sum(-1)
    vyy = (py * dy**2).sum(-1)
    vxy = (prob * dy[..., :, None] * dx[..., None, :]).sum((-2, -1))
    cov = torch.stack([torch.stack([vxx, vxy], -1), torch.stack([vxy, vyy], -1)], -2)
    conf = prob.flatten(-2).amax(-1)
    return prob, torch.stack([mx, my], -1), cov, conf


def render_gaussians(
    mu: torch.Tensor, present: torch.Tensor, size: int, var: float, summed: bool = False
) -> torch.Tensor:
    """Gaussian maps at keypoints: mu (B, N, K, 2) -> (B, N*K, size, size); absent agents give 0.

    With ``summed`` the N agent copies of keypoint k share one channel: (B, K, size, size).
    """
    g = grid(size, mu.device)
    # exp(-(dx^2 + dy^2) / 2v) = exp(-dx^2 / 2v) exp(-dy^2 / 2v): an outer product of 1-D maps
    gx = torch.exp(-((g - mu[..., 0:1]) ** 2) / (2 * var))  # (B, N, K, size) along x
    gy = torch.exp(-((g - mu[..., 1:2]) ** 2) / (2 * var)) / math.sqrt(2 * math.pi * var)
    gy = gy * present[:, :, None, None].to(gy.dtype)
    if summed:  # accumulate agent by agent: no (B, N, K, size, size) tensor
        maps = gy[:, 0, :, :, None] * gx[:, 0, :, None, :]
        for n in range(1, gy.shape[1]):
            maps = maps + gy[:, n, :, :, None] * gx[:, n, :, None, :]
        return maps
    return (gy[..., :, None] * gx[..., None, :]).flatten(1, 2)


# ----------------------------------------------------------------------------- reconstruction


class UpBlock(nn.Module):
    """Upsample x2, join the keypoint Gaussians, two conv-BN-ReLU (the B-KinD BasicBlock).

    B-KinD renders the Gaussians at the block's input resolution and upsamples them with the
    features; rendering them at the upsampled resolution (same variance in normalised
    coordinates) gives the same maps, sharper, without upsampling 2 K N channels.
    """

    def __init__(self, cin: int, n_gauss: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(_conv_bn(cin + n_gauss, cout), _conv_bn(cout, cout))

    def forward(self, x: torch.Tensor, gaussians: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.body(torch.cat([x, gaussians.to(x.dtype)], 1))


class Decoder(nn.Module):
    """Appearance features (stride 32) + keypoint Gaussians at every scale -> the target.

    ``out_channels``: 1 for the structural difference, 3 for an image target.
    """

    def __init__(
        self,
        c_app: int,
        n_gauss: int,
        n_up: int,
        dropout: float,
        app_channels: int | None,
        out_channels: int = 1,
    ):
        super().__init__()
        self.project = nn.Conv2d(c_app, app_channels, 1) if app_channels else nn.Identity()
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()
        c = base = app_channels or c_app
        self.blocks = nn.ModuleList()
        for level in range(n_up):
            cout = max(8, base // 2 ** (level + 1))  # halving, as 2048 -> 1024 -> ... -> 64
            self.blocks.append(UpBlock(c, n_gauss, cout))
            c = cout
        self.out = nn.Conv2d(c, out_channels, 1)

    def forward(self, appearance: torch.Tensor, gaussians: list[torch.Tensor]) -> torch.Tensor:
        x = self.dropout(self.project(appearance))
        for block, g in zip(self.blocks, gaussians, strict=True):
            x = block(x, g)
        return self.out(x)


# ----------------------------------------------------------------------------- the model


class BKinD(nn.Module):
    """B-KinD-multi (``masking: per_agent``) or B-KinD (``masking: none``).

    Parameters
    ----------
    cfg
        The stage config as a dict (:class:`stages.discover.DiscoverConfig` fields) plus
        ``n_copies``: agent copies of the heatmaps (agents per input; 1 for crops and for
        ``masking: none``).
    """

    def __init__(self, cfg: dict[str, Any]):
        super().__init__()
        self.k = int(cfg["keypoints"])
        self.n = int(cfg["n_copies"])
        self.size = int(cfg["image_size"])
        self.masking = cfg["masking"]
        self.gate = cfg["gate"]
        self.gauss_vars = tuple(float(v) for v in cfg["gauss_vars"])
        if cfg["backbone"] == "small":
            self.encoder: nn.Module = SmallEncoder(cfg["width"])
        else:
            self.encoder = ResNetEncoder(cfg["backbone"], cfg["weights"])
        chans = self.encoder.channels
        self.head = KeypointHead(chans, max(16, round(256 * cfg["width"])), self.k)
        self.n_up = 5 + int(round(math.log2(cfg["target_scale"])))
        self.summed = cfg.get("decoder_gaussians", "per_agent") == "summed"
        self.decoder = Decoder(
            chans[-1],
            2 * self.k * (1 if self.summed else self.n),
            self.n_up,
            cfg["dropout"],
            cfg.get("appearance_channels"),
            # models saved before image targets existed reconstruct the structural difference
            1 if cfg.get("target", "structure") == "structure" else 3,
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def keypoints(
        self, images: torch.Tensor, masks: torch.Tensor | None = None
    ) -> tuple[list[torch.Tensor], Keypoints]:
        """Encoder features and keypoints of images (B, 3, S, S) in [0, 1].

        ``masks`` (B, N, S, S) (bool or 0/1) gate the heatmap copies; ignored (one ungated copy)
        with ``masking: none``. A mask is reduced to heatmap resolution by max-pooling, so any
        heatmap cell touching the agent is inside its mask.
        """
        feats = self.encoder((images - self.mean) / self.std)
        raw = self.head(feats)
        gate = None
        if self.masking == "per_agent" and masks is not None:
            stride = images.shape[-1] // raw.shape[-1]
            gate = F.max_pool2d(masks.float(), stride) > 0.5
        logits, present = gate_heatmaps(raw.float(), gate, self.gate)
        prob, mu, cov, conf = soft_argmax(logits)
        return feats, Keypoints(mu, cov, conf, present, prob)

    def decode(self, appearance: torch.Tensor, kp_t: Keypoints, kp_u: Keypoints) -> torch.Tensor:
        """Reconstruct the target from the appearance of I_t and the keypoints of both frames."""
        side = appearance.shape[-1]
        gaussians = []
        for level in range(self.n_up):
            size, var = side * 2 ** (level + 1), self.gauss_vars[level]
            gaussians.append(
                torch.cat(
                    [
                        render_gaussians(kp_t.mu, kp_t.present, size, var, self.summed),
                        render_gaussians(kp_u.mu, kp_u.present, size, var, self.summed),
                    ],
                    1,
                )
            )
        return self.decoder(appearance, gaussians)

    def forward(
        self,
        img_t: torch.Tensor,
        img_u: torch.Tensor,
        masks_t: torch.Tensor | None = None,
        masks_u: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, Keypoints, Keypoints]:
        """Reconstruction (B, 1 or 3, S', S') and the keypoints of both frames of each pair."""
        b = img_t.shape[0]
        masks = None if masks_t is None else torch.cat([masks_t, masks_u])
        feats, kp = self.keypoints(torch.cat([img_t, img_u]), masks)
        kp_t = Keypoints(*(x[:b] for x in kp))
        kp_u = Keypoints(*(x[b:] for x in kp))
        return self.decode(feats[-1][:b], kp_t, kp_u), kp_t, kp_u
