"""Training step time of the discovery model: per-agent masking against the B-KinD baseline.

Both variants run the real training step (batch preparation, forward, all losses with the
curriculum on, backward, Adam) on the same synthetic frames, interleaved round by round so
that load from other processes hits both alike. Prints a markdown table.

    nice -n 10 .venv/bin/python benchmarks/discover_step.py --sizes 128 256 --threads 2
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch

from stages.discover import DiscoverConfig
from stages.discover.data import TrainingData
from stages.discover.losses import compute_losses, resolve_recon_loss
from stages.discover.train import build_model, model_config, prepare_batch

# masking and decoder_gaussians of each timed variant
VARIANTS = {
    "none": ("none", "summed"),
    "per_agent (summed Gaussians, default)": ("per_agent", "summed"),
    "per_agent (2KN Gaussian channels, paper)": ("per_agent", "per_agent"),
}


def synthetic_data(size: int, n: int, agents: int, seed: int = 0) -> TrainingData:
    """Random-texture frames with moving disc-shaped agents (content does not affect timing)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    images = rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8)
    labels = np.zeros((n, size, size), np.uint8)
    for i in range(n):
        for a in range(1, agents + 1):
            cx, cy = rng.uniform(0.2, 0.8, 2) * size
            labels[i][(xx - cx) ** 2 + (yy - cy) ** 2 < (size / 8) ** 2] = a
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    index = np.stack([np.zeros(n), np.arange(n), np.zeros(n)], 1).astype(np.int64)
    return TrainingData(images, labels, pairs, index, "frame", agents, video_ids=["synthetic"])


def make_step(cfg: DiscoverConfig, data: TrainingData, device: str):
    """A closure running one full training step on a fixed batch."""
    from stages.discover.data import PairDataset

    recon, _ = resolve_recon_loss(cfg.recon_loss, cfg.vgg_weights)
    torch.manual_seed(0)
    model = build_model(model_config(cfg, data, recon), device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ds = PairDataset(data, cfg)
    raw = torch.utils.data.default_collate([ds[(0, i, i)] for i in range(cfg.batch_size)])

    def step(i: int) -> None:
        batch = prepare_batch(raw, cfg, data, device)
        terms = compute_losses(model, batch, cfg, epoch=cfg.curriculum_epoch, step=i, vgg=None)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--steps", type=int, default=8, help="timed steps per variant and size")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--keypoints", type=int, default=10)
    ap.add_argument("--agents", type=int, default=2)
    ap.add_argument("--backbone", default="small")
    ap.add_argument("--width", type=float, default=0.25)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} threads, device {args.device}"
    )
    print(
        f"config: backbone {args.backbone}, width {args.width}, K={args.keypoints}, "
        f"N={args.agents}, batch {args.batch} pairs, losses: mse + separation + equivariance (1 rotation)\n"
    )
    print(
        "| input px | variant | median ms/step | pairs/s | frames/s (2 per pair) | overhead vs none |"
    )
    print("|---|---|---|---|---|---|")
    for size in args.sizes:
        data = synthetic_data(size, args.batch + 1, args.agents)
        steps, times = {}, {}
        for name, (masking, gaussians) in VARIANTS.items():
            cfg = DiscoverConfig(
                keypoints=args.keypoints,
                image_size=size,
                backbone=args.backbone,
                width=args.width,
                batch_size=args.batch,
                masking=masking,
                decoder_gaussians=gaussians,
                curriculum_epoch=0,
                recon_loss="mse",
            )
            steps[name] = make_step(cfg, data, args.device)
            times[name] = []
            for i in range(args.warmup):
                steps[name](i)
        for i in range(args.steps):  # interleaved: both variants see the same machine load
            for masking, step in steps.items():
                t0 = time.perf_counter()
                step(i)
                times[masking].append(time.perf_counter() - t0)
        base = statistics.median(times["none"])
        for name in VARIANTS:
            med = statistics.median(times[name])
            over = "" if name == "none" else f"{100 * (med / base - 1):+.1f}%"
            print(
                f"| {size} | {name} | {1000 * med:.0f} | {args.batch / med:.1f} | "
                f"{2 * args.batch / med:.1f} | {over} |"
            )


if __name__ == "__main__":
    main()
