"""Keypoint discovery stage: the self-supervised B-KinD-multi model (and the B-KinD baseline).

This module is the light declaration (no torch import): the config dataclass
:class:`DiscoverConfig` and the stage :data:`STAGE`. The model is in :mod:`.model`, the losses
and their assembly into one step's loss in :mod:`.losses`, the training data in :mod:`.data`, the
training loop in :mod:`.train`, its checkpoints and ``model.pt`` in :mod:`.checkpoint`, its
multi-process (torchrun) parts in :mod:`.ddp`, the stage function in :mod:`.run` and the stable
inference API (used by the heatmaps stage) in :mod:`.inference`.

Artifacts (in ``<workdir>/discover/``):

``model.pt``
    The trained model: ``torch.load(path, weights_only=True)`` gives a dict of plain tensors
    and containers (``model`` state, ``config`` dict, ``meta``); load it with
    :func:`stages.discover.inference.load_model`.
``history.parquet``
    One row per training step: step, epoch, loss and its terms, learning rate, wall seconds.
``config.json``
    The resolved training configuration (with the crop size and loss actually used).
``loss.png``, ``overlays/epoch_NNN.png``
    The loss curve and one keypoint overlay per epoch.

Intermediate checkpoints live in ``discover/checkpoints/`` while training; they are not
artifacts, so they do not affect freshness, and they are removed when training completes,
except after a ``minutes`` stop (a re-run with a larger limit continues from them).

The budget: ``steps: auto`` trains the epoch schedule on CUDA and at most 600 steps of it on a
CPU (:data:`CPU_STEPS`, :meth:`DiscoverConfig.total_steps`); the manifest's ``info`` records the
budget asked for, the resolved ``total_steps``, the ``steps`` run, ``wall_seconds`` and
``stopped_by`` (``steps`` or ``minutes``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.stage import Artifact, Stage

HISTORY_SCHEMA = pa.schema(
    [
        ("step", pa.int64()),
        ("epoch", pa.int32()),
        ("loss", pa.float64()),
        ("reconstruction", pa.float64()),
        ("separation", pa.float64()),
        ("equivariance", pa.float64()),
        ("lr", pa.float64()),
        ("seconds", pa.float64()),
    ]
)
"""``history.parquet``: one row per optimiser step (``step`` from 1, ``epoch`` from 0, the
weighted ``loss`` and its unweighted terms, the learning rate, and cumulative training seconds)."""
HISTORY_COLUMNS = tuple(HISTORY_SCHEMA.names)
"""The history's columns in order: the keys of a training step's row."""

# Fields that change how training is carried out but not its result: a checkpoint written
# under different values of these can still be resumed.
NON_MATH_FIELDS = ("workers", "cache_mb", "checkpoint_every", "overlay_samples")

CPU_STEPS = 600
"""The most steps ``steps: auto`` trains on a CPU: the budget of the CPU recipe in BENCHMARKS.md,
"Real fly videos" (``benchmarks/real_flies.py``: 3 epochs of 200 steps, batch 16, 64 px
heading-aligned crops), at which the trained keypoints were 32% (centered_pair) and 91%
(fly_pair_3000) below the mask-centroid %-MSE and below the untrained control (1.8 and 11 CPU
minutes with the segment import and heatmaps, 1 torch thread)."""


@dataclass(frozen=True)
class DiscoverConfig:
    """Settings of the discovery stage (the ``stages.discover`` section of a project file).

    Model
    -----
    keypoints
        K, keypoints per agent.
    masking
        ``per_agent``: B-KinD-multi, K heatmaps copied once per agent and gated by that agent's
        mask; ``none``: the single-agent B-KinD baseline (K keypoints for the whole frame).
    gate
        How a mask gates a heatmap: ``logits`` sets the logits outside the mask to minus
        infinity (no softmax mass can leave the agent); ``multiply`` multiplies the raw heatmap
        by the mask as in the paper (a zeroed logit still carries mass). Default ``logits``: in
        the issue-10 prototype on real flies it gave 0.142 %-MSE against 0.263 for ``multiply``,
        and kept 98% of keypoints inside their animal (68% with ``multiply``).
    backbone
        ``small`` (a plain conv encoder sized by ``width``, for CPUs) or ``resnet18/34/50``.
    weights
        Encoder initialisation: ``none`` (random), ``imagenet`` (torchvision's local cache only,
        never downloaded) or the path of a state_dict file.
    width
        Channel multiplier of the small encoder (64..512 x width) and of the keypoint head
        (256 x width). The decoder's widths halve from the encoder's last features: with
        resnet50, the paper's 2048+2KN -> 1024 -> 512 -> 256 -> 128 -> 64.
    appearance_channels
        If set, the appearance features entering the decoder are first projected to this many
        channels (a narrower appearance path keeps the decoder from memorising frames).
    dropout
        Dropout probability on the appearance features.
    gauss_vars
        Variance (in [-1, 1] image coordinates) of the rendered keypoint Gaussians at each decoder
        scale, coarse to fine (the B-KinD code's values).
    decoder_gaussians
        ``per_agent``: the decoder gets 2 K N Gaussian channels (one per agent copy and keypoint,
        as in the paper); ``summed``: the N copies of keypoint k share a channel (2 K channels).
        Each copy lies inside its own agent's mask, so the sum keeps every keypoint's position;
        only the agent identity, which the reconstruction does not need, is dropped. Default
        ``summed``: the decoder's Gaussian inputs dominate its cost at high resolution, and
        ``per_agent`` costs about 40-50% more per step (``benchmarks/discover_step.py``),
        ``summed`` a few percent.

    Input
    -----
    image_size
        Side of the square network input (multiple of 32); ``None``: 64 for crops, 128 for
        whole frames.
    letterbox
        Keep the aspect ratio by padding (``True``) or stretch to the square.
    input
        ``frame``: whole frames; ``crop``: one fixed-size crop around each agent's mask centroid
        per frame and agent (each frame gives N samples); ``auto`` (default): crops with
        per-agent masking, whole frames with ``masking: none`` (the single-agent B-KinD
        baseline of the paper). Agent-centred, heading-aligned crops are the default because
        they were the lever that made discovered keypoints carry pose on the real fly videos
        (issue-10 research; BENCHMARKS.md, "Real flies").
    crop_size
        Crop side in frame pixels; ``None`` = ``crop_scale`` x the 95th percentile of the mask
        diameter (twice the farthest mask pixel's distance from the centroid) over training frames.
    crop_scale
        See ``crop_size``.
    align
        ``heading`` rotates each crop so the agent's heading (the segment tracks' ``heading``
        column: the long axis with its head/tail sign resolved from the motion) points to +x,
        the right of the crop; ``major_axis`` makes the mask's long axis horizontal but leaves
        the head on either side (a 180-degree ambiguity); ``none`` keeps the frame's
        orientation. In the issue-10 prototype on real flies, ``heading`` crops gave keypoints
        42% (cp) and 89% (fp) below the mask-centroid %-MSE; without the sign most of the gain
        on cp was lost (0.056 against 0.034 %-MSE).
    crop_window
        Training pairs in crop mode: ``same`` cuts frame t+T with the window (centre and
        rotation) of the agent at t, so the body's motion between the frames shows in the
        reconstruction target, as in the issue-10 prototype; ``own`` cuts each frame around
        the agent's own pose at that time (the motion is cancelled, only the pose change
        remains). Inference always uses each frame's own window.
    isolate
        Crop mode: paint the other agents' pixels in each crop with the crop's background
        (median of its pixels outside every mask), in training and inference alike, so a
        neighbouring animal neither feeds the encoder nor moves the reconstruction target.
        The default since it was measured (``benchmarks/real_flies.py``, 600 steps, chosen on
        the train-frames-only val score): val %-MSE 0.0272 -> 0.0240 (centered_pair) and
        0.0079 -> 0.0077 (fly_pair_3000); test 0.0561 -> 0.0506 and 0.0080 -> 0.0078.
    frame_gap
        T of the frame pairs (t, t+T); a list trains on several gaps.
    frame_stride
        Use every n-th frame as a pair start.

    Target and losses
    -----------------
    target
        What the decoder reconstructs: ``structure`` (the default, B-KinD's structural
        difference ``1 - cs(I_t, I_t+T)``, one channel); ``image``, frame t+T itself (its
        three channels, after Jakab et al.; the paper's "Image Recon." row); ``image_bbox``,
        frame t+T inside each agent's bounding box in that frame only (dilated by
        ``region_dilate``; the paper's "Image Recon. bbox" row).
    target_scale
        Resolution of the reconstruction target relative to the input (1, 0.5 or 0.25).
    target_region
        ``agents``: the target is kept only inside the agents' masks (of both frames, dilated
        by ``region_dilate`` input pixels), as in B-KinD-multi; ``frame``: the whole frame;
        ``auto``: for ``target: structure``, ``agents`` with per-agent masking or crops, else
        ``frame``; for ``target: image``, ``frame`` (the whole image is reconstructed);
        ``target: image_bbox`` sets its own region and needs ``auto``.
    region_dilate
        See ``target_region``.
    recon_loss
        ``perceptual`` (VGG19 relu1_2..relu5_2 features; needs local VGG19 weights), ``mse``
        (the random-init fallback: pixel MSE plus ``grad_weight`` x an L1 loss on the image
        gradients of prediction and target) or ``auto`` (perceptual when VGG19 weights are in
        torchvision's cache or ``vgg_weights`` is given, otherwise mse).
    vgg_weights
        Path of a VGG19 state_dict for the perceptual loss.
    grad_weight
        Weight of the gradient term of the mse loss.
    change_weight
        Pixels of the mse loss are weighted by ``1 + change_weight * target`` (the target is large
        where the frames differ); 0 = uniform.
    separation_weight, separation_sigma
        Separation loss ``exp(-d^2 / 2 sigma^2)`` between the keypoints of one agent (sigma in
        [-1, 1] image coordinates; B-KinD: 0.08, weight 0.05). Off by default: on the real
        fly crops it measured no effect (issue-10 research), and on whole frames it pushed the
        keypoints to the mask edge in the first prototype.
    equivariance_weight
        Weight of the rotation-equivariance loss (keypoints of a 90/180/270-degree rotated input
        against the rotated keypoints; B-KinD: on after the curriculum epoch). Off by default,
        like the recipe that was measured on real flies; heading-aligned crops already fix the
        orientation of what the network sees.
    equivariance_rotations
        Rotated copies per step (1: one of the three at random; 3: all).
    curriculum_epoch
        Epoch (0-based) from which the separation and equivariance losses are on (B-KinD: 4).

    Augmentation
    ------------
    augment_flip
        Random horizontal and vertical flips of the pair.
    augment_rotate
        Random rotation of the pair by up to this many degrees.
    augment_brightness
        Random brightness factor in ``1 +- augment_brightness``.

    Training
    --------
    steps
        The training budget in optimiser steps. A number: exactly that many steps, in
        ``ceil(steps / steps_per_epoch)`` epochs (the last one possibly short); ``epochs`` is then
        not used. ``auto`` (default): the epoch schedule ``epochs x steps_per_epoch`` (the
        paper's, 15 epochs), on a CPU at most :data:`CPU_STEPS` (600) of it. 600 steps is the
        CPU recipe that BENCHMARKS.md measured on the real fly videos ("Real flies"); the full
        schedule of a 6-video project took about an hour on 2 cores. The cap is
        ``min(epochs x steps_per_epoch, 600)`` rather than a flat 600 so that a shorter
        schedule set with ``epochs`` and ``steps_per_epoch`` (the demo's 5 x 60, a test's
        2 x 5) keeps its number of steps on every device; for more steps on a CPU, set
        ``steps``. The manifest records the budget asked for, the resolved total, the steps run
        and what stopped training.
    minutes
        A wall-time limit on training (the training loop, summed over an interrupted run and
        its resumption): training stops at the first step boundary after it, and the model is
        saved and the stage completes as usual, with ``stopped_by: minutes`` in the manifest (a
        plain re-run finds it fresh). Its checkpoint is kept, so a re-run with a larger
        ``minutes`` (or none) continues from where it stopped. ``None``: no limit.
    epochs, steps_per_epoch
        Epochs, and steps in each (``None``: one pass over the pairs). Under ``steps: auto``
        they make the budget; epochs always count ``steps_per_epoch`` steps (the curriculum,
        the pair order of an epoch and the overlays follow them).
    batch_size, lr, weight_decay, schedule, warmup_steps
        Adam with this learning rate and L2 weight decay; ``constant`` or ``cosine`` decay after a
        linear warm-up.
    seed
        Seed of the model initialisation, sampling and augmentation.
    precision
        ``auto`` (bf16 autocast on a GPU that supports it, else fp16; fp32 on CPU), ``fp32``,
        ``bf16`` or ``fp16``.
    channels_last
        Use the channels_last memory format on CUDA.
    workers
        DataLoader worker processes.
    checkpoint_every
        Also checkpoint every N steps (0: only at the end of each epoch).
    cache_mb
        Preprocessed training frames are kept in memory up to this size, beyond it in a
        memory-mapped file in the stage folder (video is decoded once per run either way).
    overlay_samples
        Training samples drawn in each epoch's overlay PNG.
    """

    keypoints: int = 10
    masking: Literal["none", "per_agent"] = "per_agent"
    gate: Literal["multiply", "logits"] = "logits"
    backbone: Literal["small", "resnet18", "resnet34", "resnet50"] = "small"
    weights: str = "none"
    width: float = 0.25
    appearance_channels: int | None = None
    dropout: float = 0.0
    gauss_vars: tuple[float, ...] = (0.1, 0.1, 0.01, 0.01, 0.001)
    decoder_gaussians: Literal["per_agent", "summed"] = "summed"

    image_size: int | None = None
    letterbox: bool = True
    input: Literal["auto", "frame", "crop"] = "auto"
    crop_size: float | None = None
    crop_scale: float = 0.85
    align: Literal["none", "major_axis", "heading"] = "heading"
    crop_window: Literal["same", "own"] = "same"
    isolate: bool = True
    frame_gap: int | tuple[int, ...] = 6
    frame_stride: int = 1

    target: Literal["structure", "image", "image_bbox"] = "structure"
    target_scale: float = 0.5
    target_region: Literal["auto", "agents", "frame"] = "auto"
    region_dilate: int = 4
    recon_loss: Literal["auto", "perceptual", "mse"] = "auto"
    vgg_weights: str | None = None
    grad_weight: float = 0.0
    change_weight: float = 0.0
    separation_weight: float = 0.0
    separation_sigma: float = 0.08
    equivariance_weight: float = 0.0
    equivariance_rotations: int = 1
    curriculum_epoch: int = 4

    augment_flip: bool = False
    augment_rotate: float = 15.0
    augment_brightness: float = 0.2

    steps: int | Literal["auto"] = "auto"
    minutes: float | None = None
    epochs: int = 15
    steps_per_epoch: int | None = None
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    schedule: Literal["constant", "cosine"] = "constant"
    warmup_steps: int = 0
    seed: int = 0
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    channels_last: bool = True
    workers: int = 0
    checkpoint_every: int = 0
    cache_mb: int = 2048
    overlay_samples: int = 4

    def __post_init__(self) -> None:
        # Resolve the automatic choices once, so the parameter hash, the checkpoint's config
        # and every reader see the concrete values.
        if self.input == "auto":
            object.__setattr__(self, "input", "crop" if self.masking == "per_agent" else "frame")
        if self.image_size is None:
            object.__setattr__(self, "image_size", 64 if self.input == "crop" else 128)

    def gaps(self) -> tuple[int, ...]:
        """The frame gaps as a tuple."""
        return (self.frame_gap,) if isinstance(self.frame_gap, int) else tuple(self.frame_gap)

    def total_steps(self, steps_per_epoch: int, device: str) -> int:
        """The training budget in steps, ``steps`` resolved for ``device``.

        Parameters
        ----------
        steps_per_epoch
            Steps in an epoch (``steps_per_epoch``, or one pass over the training pairs).
        device
            ``cpu`` or ``cuda``.

        Returns
        -------
        ``steps`` when it is a number; for ``auto``, ``epochs x steps_per_epoch``, on a CPU at
        most :data:`CPU_STEPS`.
        """
        if self.steps != "auto":
            return self.steps
        schedule = self.epochs * steps_per_epoch
        return schedule if device == "cuda" else min(schedule, CPU_STEPS)

    def validate(self) -> None:
        """Range checks that involve values, not just types (raises ``ValueError``)."""

        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(self.keypoints >= 1, f"keypoints: must be >= 1, got {self.keypoints}")
        need(
            self.image_size >= 32 and self.image_size % 32 == 0,
            f"image_size: must be a positive multiple of 32, got {self.image_size}",
        )
        need(self.width > 0, f"width: must be positive, got {self.width}")
        need(0.0 <= self.dropout < 1.0, f"dropout: must be in [0, 1), got {self.dropout}")
        need(
            len(self.gaps()) > 0 and all(g >= 1 for g in self.gaps()),
            f"frame_gap: gaps must be >= 1, got {self.frame_gap}",
        )
        need(self.frame_stride >= 1, f"frame_stride: must be >= 1, got {self.frame_stride}")
        need(
            self.target_scale in (1.0, 0.5, 0.25),
            f"target_scale: must be 1, 0.5 or 0.25, got {self.target_scale}",
        )
        need(
            len(self.gauss_vars) >= 5 and all(v > 0 for v in self.gauss_vars),
            f"gauss_vars: need 5 positive variances, got {self.gauss_vars}",
        )
        need(
            self.crop_size is None or self.crop_size > 1, f"crop_size: too small: {self.crop_size}"
        )
        need(self.crop_scale > 0, f"crop_scale: must be positive, got {self.crop_scale}")
        need(
            self.equivariance_rotations in (1, 2, 3),
            f"equivariance_rotations: must be 1, 2 or 3, got {self.equivariance_rotations}",
        )
        need(self.steps == "auto" or self.steps >= 1, f"steps: must be >= 1, got {self.steps}")
        need(
            self.minutes is None or self.minutes > 0,
            f"minutes: must be positive, got {self.minutes}",
        )
        need(self.epochs >= 1, f"epochs: must be >= 1, got {self.epochs}")
        need(
            self.steps_per_epoch is None or self.steps_per_epoch >= 1,
            f"steps_per_epoch: must be >= 1, got {self.steps_per_epoch}",
        )
        need(self.batch_size >= 1, f"batch_size: must be >= 1, got {self.batch_size}")
        need(self.lr > 0, f"lr: must be positive, got {self.lr}")
        need(self.workers >= 0, f"workers: must be >= 0, got {self.workers}")
        need(
            self.checkpoint_every >= 0,
            f"checkpoint_every: must be >= 0, got {self.checkpoint_every}",
        )
        need(self.cache_mb >= 0, f"cache_mb: must be >= 0, got {self.cache_mb}")
        need(
            self.target != "image_bbox" or self.target_region == "auto",
            f"target_region: target image_bbox reconstructs inside the agents' boxes; "
            f"leave target_region auto, got {self.target_region!r}",
        )
        need(self.region_dilate >= 0, f"region_dilate: must be >= 0, got {self.region_dilate}")
        need(
            self.appearance_channels is None or self.appearance_channels >= 1,
            f"appearance_channels: must be >= 1, got {self.appearance_channels}",
        )
        need(
            0.0 <= self.augment_brightness < 1.0,
            f"augment_brightness: must be in [0, 1), got {self.augment_brightness}",
        )
        need(
            self.weights == "none" or self.backbone != "small",
            "weights: a file or imagenet weights need a resnet backbone",
        )


def _train_videos(project: Project) -> list[VideoSpec]:
    return project.split("train")


def weight_files(project: Project, cfg: DiscoverConfig) -> list[Path]:
    """Pretrained weight files named by path in ``cfg``, resolved against the project folder."""
    named = [cfg.weights if cfg.weights not in ("none", "imagenet") else None, cfg.vgg_weights]
    return [
        p if p.is_absolute() else (project.path.parent / p).resolve()
        for p in (Path(n).expanduser() for n in named if n)
    ]


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    from pipeline.config import config_from_dict

    cfg = config_from_dict(
        DiscoverConfig, project.stages.get("discover"), f"{project.path}: stages.discover"
    )
    return [video.path, *weight_files(project, cfg)]


STAGE = Stage(
    name="discover",
    upstream=("segment",),
    per_video=False,
    config=DiscoverConfig,
    artifacts=(
        Artifact("model", None, per_video=False, filename="model.pt"),
        Artifact("history", HISTORY_SCHEMA, per_video=False),
        Artifact("config", None, per_video=False, filename="config.json"),
    ),
    run="stages.discover.run:run",
    code=("stages.discover",),
    videos=_train_videos,
    inputs=_inputs,
    description="self-supervised keypoint discovery (B-KinD-multi; masking: none = B-KinD)",
    distributed=True,  # torchrun: DistributedDataParallel, rank 0 writes (stages.discover.ddp)
)
