"""The discovery stage function: build the training pairs, train (or resume), write artifacts."""

from __future__ import annotations

import dataclasses
import logging
import shutil

import torch

from pipeline.stage import StageContext
from pipeline.store import (
    ArtifactError,
    atomic_path,
    atomic_write_json,
    canonical_json,
    hash_file,
    hash_text,
)
from stages.discover import weight_files
from stages.discover.data import VideoSource, build_training_data
from stages.discover.train import json_config, model_file, train

log = logging.getLogger(__name__)


def data_fingerprint(sources: list[VideoSource], n_agents: int) -> str:
    """Identifies the training data: mask contents, video file identity and agent count."""
    parts = []
    for s in sources:
        st = s.video.stat()
        parts.append([s.video_id, str(s.video), st.st_size, st.st_mtime_ns, hash_file(s.masks)])
    return hash_text(canonical_json([parts, n_agents]))


def run(ctx: StageContext) -> None:
    """Train the discovery model on the train-split videos (see :mod:`stages.discover`)."""
    cfg = ctx.config
    files = weight_files(ctx.project, cfg)
    if cfg.weights not in ("none", "imagenet"):
        cfg = dataclasses.replace(cfg, weights=str(files.pop(0)))
    if cfg.vgg_weights:
        cfg = dataclasses.replace(cfg, vgg_weights=str(files.pop(0)))
    if not ctx.videos:
        raise ValueError(
            f"{ctx.project.path}: discover: the project has no videos with split: train"
        )
    sources = []
    for v in ctx.videos:
        masks = ctx.upstream_path("segment", "masks", v.id)
        if not masks.is_file():
            raise ArtifactError(f"{masks}: masks of train video {v.id!r} are missing (run segment)")
        sources.append(VideoSource(v.id, v.path, masks))
    cache_dir = ctx.out_dir / "cache"
    try:
        data = build_training_data(sources, cfg, ctx.project.agents, cache_dir=cache_dir)
        data.fingerprint = data_fingerprint(sources, ctx.project.agents)
        result = train(data, cfg, ctx.out_dir, ctx.device)
    finally:
        shutil.rmtree(cache_dir, ignore_errors=True)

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
    # The final model is written: the intermediate checkpoint has served its purpose, and a
    # forced re-run must train afresh.
    shutil.rmtree(ctx.out_dir / "checkpoints", ignore_errors=True)
    log.info(
        "discover: %d steps, final loss %.4g, %s reconstruction loss",
        result.info["steps"],
        result.info["final_loss"],
        result.info["recon_loss"],
    )
