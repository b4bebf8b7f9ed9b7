"""The discovery stage function: build the training pairs, train (or resume), write artifacts.

Under ``torchrun`` every rank runs this function: each builds the same training pairs (in a
cache folder of its own), trains its share of every global batch (see
:mod:`stages.discover.ddp`), and rank 0 alone writes ``model.pt``, the history, the config and
the pictures, and records them for the manifest.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil

import torch

from pipeline.errors import BkindError
from pipeline.stage import StageContext
from pipeline.store import (
    ArtifactError,
    atomic_path,
    atomic_write_json,
    canonical_json,
    hash_file,
    hash_text,
)
from pipeline.video import source_range
from stages.discover import weight_files
from stages.discover.checkpoint import json_config, model_file
from stages.discover.data import VideoSource, build_training_data
from stages.discover.ddp import local_batch_size
from stages.discover.train import train

log = logging.getLogger(__name__)


def data_fingerprint(sources: list[VideoSource], n_agents: int) -> str:
    """Identifies the training data: mask contents, video file identity and agent count."""
    parts = []
    for s in sources:
        st = source_range(s.video)[0].stat()
        parts.append([s.video_id, str(s.video), st.st_size, st.st_mtime_ns, hash_file(s.masks)])
        if s.tracks is not None:
            parts[-1].append(hash_file(s.tracks))
    return hash_text(canonical_json([parts, n_agents]))


def run(ctx: StageContext) -> None:
    """Train the discovery model on the train-split videos (see :mod:`stages.discover`)."""
    cfg = ctx.config
    files = weight_files(ctx.project, cfg)
    if cfg.weights not in ("none", "imagenet"):
        cfg = dataclasses.replace(cfg, weights=str(files.pop(0)))
    if cfg.vgg_weights:
        cfg = dataclasses.replace(cfg, vgg_weights=str(files.pop(0)))
    if ctx.dist.enabled:
        # Fail before the (slow) preprocessing when the global batch cannot be split.
        local_batch_size(cfg.batch_size, ctx.dist.world_size)
    if not ctx.videos:
        raise BkindError(
            f"{ctx.project.path}: discover: the project has no videos with split: train"
        )
    sources = []
    for v in ctx.videos:
        masks = ctx.upstream_path("segment", "masks", v.id)
        if not masks.is_file():
            raise ArtifactError(f"{masks}: masks of train video {v.id!r} are missing (run segment)")
        heading = cfg.input == "crop" and cfg.align == "heading"
        tracks = ctx.upstream_path("segment", "tracks", v.id) if heading else None
        sources.append(VideoSource(v.id, v.source, masks, tracks))
    # Each rank memory-maps its own copy of an oversized cache: one rank must never truncate
    # or delete a file that another has mapped.
    cache_dir = ctx.out_dir / ("cache" if ctx.is_main else f"cache.rank{ctx.dist.rank}")
    try:
        data = build_training_data(sources, cfg, ctx.project.agents, cache_dir=cache_dir)
        data.fingerprint = data_fingerprint(sources, ctx.project.agents)
        result = train(data, cfg, ctx.out_dir, ctx.device, resume=not ctx.forced)
    finally:
        shutil.rmtree(cache_dir, ignore_errors=True)
    if not ctx.is_main:
        return

    model_path = ctx.path("model")
    with atomic_path(model_path) as tmp:
        torch.save(model_file(result), tmp)
    ctx.record_file(model_path)
    ctx.write_table("history", result.history)
    atomic_write_json(ctx.path("config"), {"stage": json_config(cfg), "model": result.model_config})
    ctx.record_file(ctx.path("config"))
    for png in [ctx.out_dir / "loss.png", *sorted((ctx.out_dir / "overlays").glob("epoch_*.png"))]:
        if png.is_file():
            ctx.record_file(png)
    ctx.info.update(result.info)
    if result.info["stopped_by"] == "minutes":
        # The run is done (its manifest says where it stopped); the checkpoint stays so that a
        # re-run with a larger `minutes`, or none, continues from this step.
        log.info(
            "discover: stopped by the %g-minute limit; %s kept for a longer one",
            cfg.minutes,
            ctx.out_dir / "checkpoints",
        )
    else:
        # The final model is written: the intermediate checkpoint has served its purpose, and
        # a forced re-run must train afresh.
        shutil.rmtree(ctx.out_dir / "checkpoints", ignore_errors=True)
    log.info(
        "discover: %d of %d steps, final loss %.4g, %s reconstruction loss",
        result.info["steps"],
        result.info["total_steps"],
        result.info["final_loss"],
        result.info["recon_loss"],
    )
