"""The training loop: Adam on frame pairs, exact resume, history and per-epoch pictures.

:func:`train` builds the model (:func:`build_model`), resumes from a checkpoint when one fits,
and runs the budget's steps (``steps``, resolved for the device by
:meth:`~stages.discover.DiscoverConfig.total_steps`, or fewer when the ``minutes`` limit comes
first) under one progress bar over the whole run, with its ETA: each batch is moved to the device with its masks, reconstruction target and
target region (:func:`prepare_batch`), the loss is computed, and the optimiser steps at
:func:`learning_rate`. The loss terms and their weighting are in :mod:`stages.discover.losses`,
the checkpoint and ``model.pt`` formats in :mod:`stages.discover.checkpoint`, and the
multi-process parts in :mod:`stages.discover.ddp`.

Reproducibility: the model is initialised from ``seed``; the pair order of an epoch, each
sample's augmentation and each step's rotation depend only on (seed, epoch, position / step);
dropout draws from torch's global generator, whose state is checkpointed. A run resumed from a
checkpoint therefore takes the same steps as an uninterrupted one (bitwise on CPU).

Under ``torchrun`` every rank runs :func:`train` on its share of every global batch and rank 0
alone writes into ``out_dir`` (see :mod:`stages.discover.ddp`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.distributed import DistInfo, barrier, dist_info, init_process_group
from pipeline.progress import progress
from pipeline.store import ArtifactError
from stages.discover import HISTORY_COLUMNS, DiscoverConfig
from stages.discover.checkpoint import (
    checkpoint_state,
    json_config,
    load_checkpoint,
    restore,
    resumable,
    resume_key,
    save_checkpoint,
)
from stages.discover.data import (
    EpochSampler,
    PairDataset,
    TrainingData,
    agent_masks,
    epoch_order,
)
from stages.discover.ddp import (
    RankSampler,
    any_rank,
    global_values,
    local_batch_size,
    sync_batchnorm,
    wrap_model,
)
from stages.discover.losses import (
    Batch,
    VGGPerceptual,
    compute_losses,
    cs_target,
    dilate,
    resolve_recon_loss,
)
from stages.discover.model import BKinD

log = logging.getLogger(__name__)


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: BKinD
    model_config: dict[str, Any]
    history: pd.DataFrame
    info: dict[str, Any]
    overlays: list[Path]


def model_config(cfg: DiscoverConfig, data: TrainingData, recon: str) -> dict[str, Any]:
    """The resolved config stored with a model: the stage config plus what training decided."""
    d = json_config(cfg)
    d.update(
        n_copies=data.n_agents if (data.mode == "frame" and cfg.masking == "per_agent") else 1,
        n_agents=data.n_agents,
        crop_size=data.crop_size,
        recon_loss_used=recon,
    )
    return d


def amp_dtype(precision: str, device: str) -> torch.dtype | None:
    """Autocast dtype for ``precision`` on ``device`` (``None``: full fp32)."""
    if device != "cuda" or precision == "fp32":
        return None
    if precision == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]


def learning_rate(cfg: DiscoverConfig, step: int, total: int) -> float:
    """Learning rate of (0-based) ``step``."""
    lr = cfg.lr
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "cosine":
        t = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
        return lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))
    return lr


def agent_boxes(masks: torch.Tensor) -> torch.Tensor:
    """(B, N, S, S) bool masks -> the same shape, true inside each mask's bounding box."""
    rows, cols = masks.any(-1), masks.any(-2)  # (B, N, S): rows / columns the mask reaches

    def span(hit: torch.Tensor) -> torch.Tensor:
        # from the first to the last hit: reached from the start and from the end
        return (hit.cumsum(-1) > 0) & (hit.flip(-1).cumsum(-1).flip(-1) > 0)

    return span(rows)[..., :, None] & span(cols)[..., None, :]


def prepare_batch(
    raw: dict[str, torch.Tensor], cfg: DiscoverConfig, data: TrainingData, device: str
) -> Batch:
    """Move a collated batch to the device and compute masks, target and target region."""
    nb = device == "cuda"
    img_t = raw["img_t"].to(device, non_blocking=nb).float() / 255.0
    img_u = raw["img_u"].to(device, non_blocking=nb).float() / 255.0
    lab_t = raw["lab_t"].to(device, non_blocking=nb)
    lab_u = raw["lab_u"].to(device, non_blocking=nb)
    n = data.n_agents
    all_t, all_u = agent_masks(lab_t, n, data.mode), agent_masks(lab_u, n, data.mode)
    per_agent = cfg.masking == "per_agent"
    stride = int(round(1 / cfg.target_scale))
    small_t = F.avg_pool2d(img_t, stride) if stride > 1 else img_t
    small_u = F.avg_pool2d(img_u, stride) if stride > 1 else img_u
    if cfg.target == "structure":
        with torch.no_grad():
            target = cs_target(small_t, small_u)
    else:  # image and image_bbox: frame t+T itself
        target = small_u
    use_region = cfg.target_region == "agents" or (
        cfg.target_region == "auto"
        and cfg.target == "structure"
        and (per_agent or data.mode == "crop")
    )
    region = None
    if cfg.target == "image_bbox":
        boxes = dilate(agent_boxes(all_u).any(1, keepdim=True).float(), cfg.region_dilate)
        region = F.max_pool2d(boxes, stride) if stride > 1 else boxes
    elif use_region:
        union = (all_t.any(1, keepdim=True) | all_u.any(1, keepdim=True)).float()
        union = dilate(union, cfg.region_dilate)
        region = F.max_pool2d(union, stride) if stride > 1 else union
    if cfg.channels_last and device == "cuda":
        img_t = img_t.contiguous(memory_format=torch.channels_last)
        img_u = img_u.contiguous(memory_format=torch.channels_last)
    return Batch(
        img_t, img_u, all_t if per_agent else None, all_u if per_agent else None, target, region
    )


def build_model(mcfg: dict[str, Any], device: str) -> BKinD:
    """A model for a resolved model config, on ``device`` (channels_last on CUDA when asked)."""
    model = BKinD(mcfg).to(device)
    if device == "cuda" and mcfg.get("channels_last", True):
        model = model.to(memory_format=torch.channels_last)
    return model


def train(
    data: TrainingData,
    cfg: DiscoverConfig,
    out_dir: Path,
    device: str = "cpu",
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    plots: bool = True,
    resume: bool = True,
) -> TrainResult:
    """Train (or resume training) a discovery model.

    Parameters
    ----------
    data
        The preprocessed pairs (:func:`stages.discover.data.build_training_data`).
    cfg
        The stage config.
    out_dir
        Where checkpoints (``checkpoints/last.pt``) and pictures go.
    device
        ``cpu`` or ``cuda``.
    on_step
        Called after every optimiser step with (step, losses); an exception raised there stops
        training (the last checkpoint stays, and the next call resumes from it). Under torchrun
        it is called on every rank with the same (global) losses, and must behave the same on
        every rank.
    plots
        Write ``loss.png`` and ``overlays/epoch_NNN.png`` after every epoch, and after the last
        step of a short last epoch or a ``minutes`` stop (rank 0 only).
    resume
        Resume from ``checkpoints/last.pt`` when it was written for the same settings and
        data; ``False`` (``bkind run --force``) trains afresh and overwrites it, readable or not.
        A resumed run keeps the history, the training seconds and the wall seconds of the
        checkpoint, so ``minutes`` limits the training of both runs together.

    Returns
    -------
    The model, its resolved config, the history and the training facts (``info``, the
    manifest's): among them the budget asked for (``budget``: ``steps`` and ``minutes``), the
    resolved ``total_steps``, the ``steps`` run, ``wall_seconds`` and ``stopped_by``
    (``steps`` or ``minutes``). A ``minutes`` stop writes a checkpoint at the step it stopped.

    Under torchrun (``WORLD_SIZE`` > 1) every rank calls this function; see the module
    docstring. Only rank 0 writes into ``out_dir``.
    """
    world = dist_info()
    local_batch = local_batch_size(cfg.batch_size, world.world_size)
    if world.enabled:
        init_process_group(device)
    main = world.is_main
    recon_kind, vgg_path = resolve_recon_loss(cfg.recon_loss, cfg.vgg_weights)
    mcfg = model_config(cfg, data, recon_kind)
    n_pairs = len(data.pairs)
    spe = cfg.steps_per_epoch or max(1, n_pairs // cfg.batch_size)
    total = cfg.total_steps(spe, device)
    epochs = math.ceil(total / spe)
    _log_budget(cfg, spe, total, epochs, device)
    key = resume_key(cfg, data.fingerprint, total)
    ckpt_path = out_dir / "checkpoints" / "last.pt"

    torch.manual_seed(cfg.seed)
    net = build_model(mcfg, device)
    if world.enabled:
        net = sync_batchnorm(net, device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    dtype = amp_dtype(cfg.precision, device)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    vgg = VGGPerceptual(vgg_path).to(device) if vgg_path is not None else None

    step, elapsed, wall, rows = _resume(ckpt_path, key, resume, net, opt, scaler, device, total)
    model: nn.Module = net
    if world.enabled:
        # Every rank has loaded the same state (DDP also broadcasts rank 0's parameters).
        model = wrap_model(net, world.local_rank, device)

    plots = plots and main
    if step == 0 and plots:  # a fresh run: pictures of an earlier run would be misleading
        for old in [out_dir / "loss.png", *(out_dir / "overlays").glob("epoch_*.png")]:
            old.unlink(missing_ok=True)
    dataset = PairDataset(data, cfg)
    overlays: list[Path] = []
    limit = None if cfg.minutes is None else 60.0 * cfg.minutes
    origin = time.perf_counter() - wall  # the wall clock of training so far starts here

    def out_of_time() -> bool:
        if limit is None:
            return False
        # the same answer on every rank (each has its own clock)
        return any_rank(time.perf_counter() - origin >= limit, world.world_size, device)

    # A resumed run may be out of time before its first step.
    stopped_by = "minutes" if step < total and out_of_time() else "steps"
    end = step if stopped_by == "minutes" else total
    model.train()
    batches = _batches(dataset, n_pairs, spe, step, end, cfg, world, local_batch, device)
    with contextlib.closing(
        progress(batches, desc="discover", total=total, initial=step, unit="step")
    ) as bar:
        for epoch, raw in bar:
            t0 = time.perf_counter()
            batch = prepare_batch(raw, cfg, data, device)
            values = _optimizer_step(
                model, opt, scaler, batch, cfg, device, dtype, vgg, epoch, step, total, world
            )
            step += 1
            elapsed += time.perf_counter() - t0
            rows.append(
                {
                    "step": step,
                    "epoch": epoch,
                    **values,
                    "lr": opt.param_groups[0]["lr"],
                    "seconds": elapsed,
                }
            )
            if step < total and out_of_time():
                stopped_by = "minutes"
            end_of_epoch = step % spe == 0 or step == total or stopped_by == "minutes"
            if end_of_epoch or (cfg.checkpoint_every and step % cfg.checkpoint_every == 0):
                if main:
                    wall = time.perf_counter() - origin
                    save_checkpoint(
                        ckpt_path,
                        checkpoint_state(
                            key, mcfg, net, opt, scaler, device, step, elapsed, wall, rows
                        ),
                    )
                # No rank goes on (and possibly stops) before this step's checkpoint is on disk.
                barrier()
            if end_of_epoch and plots:
                overlays.append(_epoch_pictures(rows, net, data, cfg, device, out_dir, epoch))
            if on_step is not None:
                on_step(step, values)
            if stopped_by == "minutes":
                break
    wall = time.perf_counter() - origin
    if not rows:
        raise RuntimeError("discover: training ran no steps")
    history = pd.DataFrame(rows, columns=list(HISTORY_COLUMNS)).astype(
        {"step": "int64", "epoch": "int32"}
    )
    info = {
        "budget": {"steps": cfg.steps, "minutes": cfg.minutes},
        "total_steps": total,
        "steps": step,
        "stopped_by": stopped_by,
        "epochs": epochs,
        "steps_per_epoch": spe,
        "pairs": n_pairs,
        "samples": int(len(data.images)),
        "recon_loss": recon_kind,
        "device": device,
        "processes": world.world_size,
        "batch_per_process": local_batch,
        "precision": str(dtype).replace("torch.", "") if dtype else "fp32",
        "train_seconds": round(elapsed, 2),
        "wall_seconds": round(wall, 2),
        "crop_size": data.crop_size,
        "final_loss": float(history["loss"].iloc[-1]),
    }
    net.eval()
    return TrainResult(net, mcfg, history, info, overlays)


def _resume(
    ckpt_path: Path,
    key: str,
    resume: bool,
    net: nn.Module,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    device: str,
    total: int,
) -> tuple[int, float, float, list[dict[str, float]]]:
    """The steps taken, training and wall seconds and history rows to start from (0s: afresh).

    Loads ``ckpt_path`` into ``net``, ``opt``, ``scaler`` and torch's generators when ``resume``
    and the checkpoint's ``key`` matches.
    """
    if not resume and ckpt_path.is_file():
        log.info("training afresh (--force): not resuming from %s", ckpt_path)
    elif ckpt_path.is_file():
        try:
            ck = load_checkpoint(ckpt_path)
        except ArtifactError as exc:
            raise ArtifactError(f"{exc}; `bkind run --force` trains afresh") from exc
        if resumable(ck, key):
            step, elapsed, wall, rows = restore(ck, net, opt, scaler, device)
            log.info("resuming from %s at step %d of %d", ckpt_path, step, total)
            return step, elapsed, wall, rows
        log.info("ignoring checkpoint %s: written for other settings or data", ckpt_path)
    return 0, 0.0, 0.0, []


def _log_budget(cfg: DiscoverConfig, spe: int, total: int, epochs: int, device: str) -> None:
    """Say how many steps the budget resolved to, and warn of a curriculum it never reaches."""
    schedule = cfg.epochs * spe
    if cfg.steps == "auto" and total < schedule:
        log.info(
            "discover: steps auto on %s: %d steps, not the %d of %d epochs x %d "
            "(set steps for more)",
            device,
            total,
            schedule,
            cfg.epochs,
            spe,
        )
    log.info("discover: %d steps, %d epoch(s) of %d steps", total, epochs, spe)
    if (cfg.separation_weight or cfg.equivariance_weight) and cfg.curriculum_epoch >= epochs:
        log.warning(
            "discover: curriculum_epoch %d is past the budget's %d epoch(s); the separation "
            "and equivariance losses never run",
            cfg.curriculum_epoch,
            epochs,
        )


def _batches(
    dataset: PairDataset,
    n_pairs: int,
    spe: int,
    step: int,
    end: int,
    cfg: DiscoverConfig,
    world: DistInfo,
    local_batch: int,
    device: str,
) -> Iterator[tuple[int, dict[str, torch.Tensor]]]:
    """(epoch, batch) for steps ``step + 1 .. end``, epoch after epoch (the last may be short)."""
    while step < end:
        epoch, start = divmod(step, spe)
        steps = min(spe, end - epoch * spe)  # this epoch's steps within the budget
        order = epoch_order(n_pairs, spe * cfg.batch_size, cfg.seed, epoch)
        order = order[: steps * cfg.batch_size]
        loader = _epoch_loader(dataset, order, epoch, start, cfg, world, local_batch, device)
        for raw in loader:
            yield epoch, raw
        step = epoch * spe + steps


def _epoch_loader(
    dataset: PairDataset,
    order: np.ndarray,
    epoch: int,
    start: int,
    cfg: DiscoverConfig,
    world: DistInfo,
    local_batch: int,
    device: str,
) -> torch.utils.data.DataLoader:
    """The batches of ``epoch`` from its step ``start`` on (this rank's share under torchrun)."""
    sampler = (
        RankSampler(order, epoch, start, cfg.batch_size, world.rank, world.world_size)
        if world.enabled
        else EpochSampler(order, epoch, start * cfg.batch_size)
    )
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=local_batch,
        sampler=sampler,
        num_workers=cfg.workers,
        pin_memory=device == "cuda",
        # A private generator: creating the iterator must not draw from the global one.
        generator=torch.Generator().manual_seed(cfg.seed + epoch),
    )


def _optimizer_step(
    model: nn.Module,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    batch: Batch,
    cfg: DiscoverConfig,
    device: str,
    dtype: torch.dtype | None,
    vgg: VGGPerceptual | None,
    epoch: int,
    step: int,
    total: int,
    world: DistInfo,
) -> dict[str, float]:
    """One Adam step at (0-based) ``step``; returns the global batch's loss terms.

    Raises ``FloatingPointError`` (before the step) when the loss is not finite.
    """
    for g in opt.param_groups:
        g["lr"] = learning_rate(cfg, step, total)
    with torch.autocast(
        device_type="cuda", dtype=dtype or torch.float32, enabled=dtype is not None
    ):
        terms = compute_losses(model, batch, cfg, epoch, step, vgg)
    values = global_values(terms, world.world_size)
    # Every rank sees the same global loss, so all of them stop together.
    if not math.isfinite(values["loss"]):
        raise FloatingPointError(
            f"discover: loss is {values['loss']} at step {step + 1} (epoch {epoch + 1}); "
            "lower lr or use precision: fp32"
        )
    opt.zero_grad(set_to_none=True)
    scaler.scale(terms["loss"]).backward()
    scaler.step(opt)
    scaler.update()
    if device == "cuda":
        torch.cuda.synchronize()  # the step's wall time includes the GPU's work
    return values


def _epoch_pictures(
    rows: list[dict[str, float]],
    net: nn.Module,
    data: TrainingData,
    cfg: DiscoverConfig,
    device: str,
    out_dir: Path,
    epoch: int,
) -> Path:
    """Write ``loss.png`` (the history so far) and the overlay of ``epoch``; returns the latter."""
    from stages.discover import plots as plotting

    hist = pd.DataFrame(rows, columns=list(HISTORY_COLUMNS))
    plotting.loss_curve(hist, out_dir / "loss.png")
    return plotting.training_overlay(
        net, data, cfg, device, out_dir / "overlays" / f"epoch_{epoch + 1:03d}.png", epoch + 1
    )
