"""The discovery model's losses: reconstruction target, loss terms, and one step's loss.

- Target: S = 1 - cs(I_t, I_t+T), the contrast-structure term of SSIM (11-pixel Gaussian window,
  sigma 1.5, averaged over colour channels) smoothed by an 11-pixel Gaussian of sigma 1, as in
  the B-KinD code; kept only inside the agents' region for B-KinD-multi.
- Reconstruction: a perceptual loss on VGG19 features relu1_2, relu2_2, relu3_2, relu4_2, relu5_2
  (plus the pixel term), each divided by the B-KinD code's normaliser, when VGG19 weights exist
  locally; otherwise the random-init fallback ``mse``: pixel MSE (optionally weighted towards
  changing pixels) plus an L1 loss between the image gradients of prediction and target, which
  keeps the edges that a perceptual loss would reward.
- Separation: ``exp(-d^2 / 2 sigma^2)`` between different keypoints of one agent.
- Rotation equivariance: keypoints of the input rotated by 90/180/270 degrees against the rotated
  keypoints of the input (the latter detached, as in the B-KinD code).

Agents whose mask is empty in a frame are left out of every keypoint loss.

:func:`compute_losses` runs the model on one step's :class:`Batch` (made by
:func:`stages.discover.train.prepare_batch`) and returns every term and their weighted sum
``loss``. Under ``torchrun`` it weights each rank's keypoint terms so that the ranks together
optimise the global batch's means over present agents (:func:`_rank_shares`).

Adding a loss
-------------
1. Config: a weight field ``<name>_weight`` (0: off) and its parameters in
   :class:`stages.discover.DiscoverConfig`, documented under "Target and losses" and
   range-checked in its ``validate``; then regenerate ``docs/configuration.md``
   (``scripts/config_reference.py``). A new field enters the checkpoints' resume key by itself.
2. The term: a function in this module, beside the others. A mean over present agents goes
   into :func:`compute_losses` as a ``(value, count)`` pair, like ``seps`` and ``eqs``, so that
   :func:`_rank_shares` keeps the multi-process objective that of one process.
3. Assembly: in :func:`compute_losses`, add ``weight * term`` to ``loss`` and the unweighted
   term to the returned dict (behind ``curriculum_epoch`` if it should wait, like the keypoint
   terms).
4. History: every key of that dict is a column of ``history.parquet`` (averaged over ranks by
   :func:`stages.discover.ddp.global_values`): add it as a float64 column to
   :data:`stages.discover.HISTORY_SCHEMA` (the trainer's rows and the checkpoint's history
   follow that schema), and to the columns of :func:`stages.discover.plots.loss_curve` to see
   it in ``loss.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stages.discover import DiscoverConfig
from stages.discover.model import BKinD, WeightsError, imagenet_weights_path, load_state_dict_file

# (pixel term, relu1_2, relu2_2, relu3_2, relu4_2, relu5_2) normalisers of the B-KinD code.
PERCEPTUAL_NORMALISERS = (100.0, 1.6, 2.3, 1.8, 2.8, 100.0)
VGG_LAYERS = (3, 8, 13, 22, 31)  # indices of relu1_2 .. relu5_2 in torchvision's vgg19.features


def gaussian_kernel(size: int, sigma: float, device=None) -> torch.Tensor:
    """A normalised (size, size) Gaussian kernel."""
    x = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def _filter(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    c = x.shape[1]
    return F.conv2d(x, kernel.expand(c, 1, *kernel.shape), groups=c)


def cs_target(
    a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5
) -> torch.Tensor:
    """S = 1 - cs(a, b) for images (B, C, H, W) in [0, 1]; returns (B, 1, H, W).

    Borders are replicated (10 pixels: half of each 11-pixel window), so the map has the
    input's size.
    """
    c2 = 0.03**2
    pad = window // 2 + 5
    a = F.pad(a.float(), (pad,) * 4, mode="replicate")
    b = F.pad(b.float(), (pad,) * 4, mode="replicate")
    k = gaussian_kernel(window, sigma, a.device)
    mu_a, mu_b = _filter(a, k), _filter(b, k)
    var_a = _filter(a * a, k) - mu_a**2
    var_b = _filter(b * b, k) - mu_b**2
    cov = _filter(a * b, k) - mu_a * mu_b
    cs = ((2 * cov + c2) / (var_a + var_b + c2)).mean(1, keepdim=True)
    return _filter(1.0 - cs, gaussian_kernel(11, 1.0, a.device))


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary dilation of (B, C, H, W) 0/1 masks by a square of side 2 radius + 1."""
    if radius <= 0:
        return mask
    k = 2 * radius + 1  # separable: a row pass, then a column pass
    mask = F.max_pool2d(mask, (1, k), stride=1, padding=(0, radius))
    return F.max_pool2d(mask, (k, 1), stride=1, padding=(radius, 0))


class VGGPerceptual(nn.Module):
    """Frozen VGG19 features at relu1_2 .. relu5_2 (weights from a local file)."""

    def __init__(self, weights: Path):
        super().__init__()
        import torchvision

        vgg = torchvision.models.vgg19(weights=None)
        state = load_state_dict_file(weights, "vgg_weights")
        state = {k: v for k, v in state.items() if k.startswith("features.")}
        vgg.load_state_dict(state, strict=False)
        self.features = vgg.features[: VGG_LAYERS[-1] + 1].eval()
        for p in self.features.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> VGGPerceptual:  # always in eval mode
        return super().train(False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in VGG_LAYERS:
                out.append(x)
        return out


def resolve_recon_loss(kind: str, vgg_weights: str | None) -> tuple[str, Path | None]:
    """Which reconstruction loss runs: ``("perceptual", weights path)`` or ``("mse", None)``."""
    if kind == "mse":
        return "mse", None
    if vgg_weights:
        path = Path(vgg_weights).expanduser()
        if not path.is_file():
            raise WeightsError(f"vgg_weights: file {path} does not exist")
        return "perceptual", path
    try:
        return "perceptual", imagenet_weights_path("vgg19")
    except WeightsError:
        if kind == "perceptual":
            raise
        return "mse", None


def reconstruction_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    region: torch.Tensor | None,
    vgg: VGGPerceptual | None = None,
    grad_weight: float = 0.5,
    change_weight: float = 0.0,
) -> torch.Tensor:
    """Reconstruction loss of pred and target (B, 1, h, w), both zeroed outside ``region``.

    With ``vgg`` the perceptual loss, otherwise the ``mse`` fallback (see the module docstring).
    """
    pred = pred.float()
    if region is not None:
        pred, target = pred * region, target * region
    if vgg is not None:
        loss = F.mse_loss(pred, target) / PERCEPTUAL_NORMALISERS[0]
        fp, ft = vgg(pred.expand(-1, 3, -1, -1)), vgg(target.expand(-1, 3, -1, -1))
        for a, b, norm in zip(fp, ft, PERCEPTUAL_NORMALISERS[1:], strict=True):
            loss = loss + F.mse_loss(a, b) / norm
        return loss
    w = 1.0 + change_weight * target if change_weight else 1.0
    loss = (w * (pred - target) ** 2).mean()
    if grad_weight:
        gx = (pred.diff(dim=-1) - target.diff(dim=-1)).abs().mean()
        gy = (pred.diff(dim=-2) - target.diff(dim=-2)).abs().mean()
        loss = loss + grad_weight * (gx + gy)
    return loss


def _masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (B, N) over ``valid`` (B, N); 0 (with gradient) when none is valid."""
    v = valid.to(values.dtype)
    return (values * v).sum() / v.sum().clamp(min=1.0)


def separation_loss(mu: torch.Tensor, present: torch.Tensor, sigma: float) -> torch.Tensor:
    """Mean ``exp(-d^2 / 2 sigma^2)`` over pairs of different keypoints of each present agent.

    mu (B, N, K, 2), present (B, N).
    """
    k = mu.shape[-2]
    if k < 2:
        return mu.sum() * 0.0
    d2 = (mu[..., :, None, :] - mu[..., None, :, :]).pow(2).sum(-1)  # (B, N, K, K)
    off = ~torch.eye(k, dtype=torch.bool, device=mu.device)
    e = torch.exp(-d2 / (2 * sigma**2))[..., off].mean(-1)  # (B, N)
    return _masked_mean(e, present)


def rotate_points(mu: torch.Tensor, k: int) -> torch.Tensor:
    """Where normalised points (..., 2) go when the image is turned by ``torch.rot90(., k)``.

    ``rot90`` (dims (-2, -1)) turns the picture 90 degrees counter-clockwise on screen: a pixel
    at (x, y) moves to (y, -x) in centred coordinates.
    """
    for _ in range(k % 4):
        mu = torch.stack([mu[..., 1], -mu[..., 0]], -1)
    return mu


def rotate_images(x: torch.Tensor, k: int) -> torch.Tensor:
    """Images or masks (..., H, W) turned by ``k`` quarter turns (see :func:`rotate_points`)."""
    return torch.rot90(x, k, dims=(-2, -1))


def equivariance_loss(
    mu_rot: torch.Tensor,
    mu_ref: torch.Tensor,
    k: int,
    present_rot: torch.Tensor,
    present_ref: torch.Tensor,
) -> torch.Tensor:
    """Mean squared distance between the keypoints of the rotated input and the rotated keypoints.

    mu_rot, mu_ref (B, N, K, 2); present_* (B, N). Zero for an exactly equivariant detector.
    """
    target = rotate_points(mu_ref.detach(), k)
    d2 = (mu_rot - target).pow(2).sum(-1).mean(-1)  # (B, N)
    return _masked_mean(d2, present_rot & present_ref)


@dataclass
class Batch:
    """A training batch on the device: images in [0, 1], masks, target and its region."""

    img_t: torch.Tensor
    img_u: torch.Tensor
    masks_t: torch.Tensor | None
    masks_u: torch.Tensor | None
    target: torch.Tensor
    region: torch.Tensor | None


def compute_losses(
    model: BKinD,
    batch: Batch,
    cfg: DiscoverConfig,
    epoch: int,
    step: int,
    vgg: VGGPerceptual | None,
) -> dict[str, torch.Tensor]:
    """All loss terms of one step (``loss`` is their weighted sum).

    ``model`` may be wrapped in DistributedDataParallel: the pair goes through the wrapper (so
    its gradients are reduced over ranks), the rotated copies through the module itself, in
    the same autograd graph.
    """
    net = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
    recon, kp_t, kp_u = model(batch.img_t, batch.img_u, batch.masks_t, batch.masks_u)
    rec = reconstruction_loss(
        recon, batch.target, batch.region, vgg, cfg.grad_weight, cfg.change_weight
    )
    zero = rec.new_zeros(())
    sep, eq = zero, zero
    if epoch >= cfg.curriculum_epoch:
        # Each keypoint term is a mean over the present agents: (value, count) pairs.
        seps: list[tuple[torch.Tensor, torch.Tensor]] = []
        eqs: list[tuple[torch.Tensor, torch.Tensor]] = []
        if cfg.separation_weight:
            sigma = cfg.separation_sigma
            seps = [
                (separation_loss(kp.mu, kp.present, sigma), kp.present.sum()) for kp in (kp_t, kp_u)
            ]
        if cfg.equivariance_weight:
            ks = np.random.default_rng([cfg.seed, step, 0x0707]).choice(
                [1, 2, 3], size=cfg.equivariance_rotations, replace=False
            )
            for k in ks.tolist():
                masks = None if batch.masks_t is None else rotate_images(batch.masks_t, k)
                _, kp_r = net.keypoints(rotate_images(batch.img_t, k), masks)
                eqs.append(
                    (
                        equivariance_loss(kp_r.mu, kp_t.mu, k, kp_r.present, kp_t.present),
                        (kp_r.present & kp_t.present).sum(),
                    )
                )
        shares = _rank_shares([c for _, c in seps + eqs])
        if shares is not None:
            seps = [(v * w, c) for (v, c), w in zip(seps, shares[: len(seps)], strict=True)]
            eqs = [(v * w, c) for (v, c), w in zip(eqs, shares[len(seps) :], strict=True)]
        if seps:
            sep = 0.5 * (seps[0][0] + seps[1][0])
        if eqs:
            eq = torch.stack([v for v, _ in eqs]).mean()
    loss = rec + cfg.separation_weight * sep + cfg.equivariance_weight * eq
    return {"loss": loss, "reconstruction": rec, "separation": sep, "equivariance": eq}


def _rank_shares(counts: list[torch.Tensor]) -> list[torch.Tensor] | None:
    """Weights that turn this rank's means over present agents into shares of global means.

    A rank's mean over its ``c`` present agents, times ``G c / C`` (``C`` present agents over
    all G ranks), averaged over the ranks as DistributedDataParallel averages gradients, is
    the mean over all ``C``: the objective of one process with the whole batch, even when the
    ranks see different numbers of agents. ``None`` in a single process.
    """
    import torch.distributed as dist

    if not counts or not (dist.is_available() and dist.is_initialized()):
        return None
    world = dist.get_world_size()
    if world == 1:
        return None
    local = torch.stack([c.float() for c in counts])
    total = local.clone()
    dist.all_reduce(total)
    return list(world * local / total.clamp(min=1.0))
