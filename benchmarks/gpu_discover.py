"""Discovery training step on a GPU: fp32 against bf16/fp16 autocast, with and without channels_last.

Runs the real training step (batch preparation, forward, all losses, backward, Adam; the same
code as the stage) at the paper's configuration by default (resnet50, 256 px, batch 5, K=10,
2 agents) for ``masking: none`` and ``per_agent``, and prints a markdown table with the CUDA
device name. ``--cpu-smoke`` runs a tiny configuration on the CPU to check the script itself.

    .venv/bin/python benchmarks/gpu_discover.py                 # on a CUDA machine
    .venv/bin/python benchmarks/gpu_discover.py --cpu-smoke     # anywhere, seconds
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from discover_step import synthetic_data  # noqa: E402  (benchmarks/ is the script's folder)

from stages.discover import DiscoverConfig
from stages.discover.data import PairDataset, TrainingData
from stages.discover.losses import compute_losses
from stages.discover.train import amp_dtype, build_model, model_config, prepare_batch


def time_steps(cfg: DiscoverConfig, data: TrainingData, device: str, steps: int, warmup: int):
    """Median seconds per training step and peak GPU memory (MB) for one configuration."""
    torch.manual_seed(0)
    model = build_model(model_config(cfg, data, "mse"), device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    dtype = amp_dtype(cfg.precision, device)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    ds = PairDataset(data, cfg)
    raw = torch.utils.data.default_collate([ds[(0, i, i)] for i in range(cfg.batch_size)])
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        batch = prepare_batch(raw, cfg, data, device)
        with torch.autocast("cuda", dtype=dtype or torch.float32, enabled=dtype is not None):
            terms = compute_losses(model, batch, cfg, cfg.curriculum_epoch, i, None)
        opt.zero_grad(set_to_none=True)
        scaler.scale(terms["loss"]).backward()
        scaler.step(opt)
        scaler.update()
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else float("nan")
    return statistics.median(times), peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny config on the CPU")
    ap.add_argument("--backbone", default="resnet50")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--batch", type=int, default=5)
    ap.add_argument("--keypoints", type=int, default=10)
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    args = ap.parse_args()
    if args.cpu_smoke:
        device = "cpu"
        args.backbone, args.size, args.batch, args.width = "small", 64, 2, 0.125
        args.steps, args.warmup = 2, 1
        precisions, layouts = ["fp32"], [False]
        print(f"CPU smoke check, torch {torch.__version__}")
    else:
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device visible; use --cpu-smoke to check the script on a CPU")
        device = "cuda"
        torch.backends.cudnn.benchmark = True
        precisions = (
            ["fp32", "bf16", "fp16"] if torch.cuda.is_bf16_supported() else ["fp32", "fp16"]
        )
        layouts = [False, True]
        print(
            f"CUDA device: {torch.cuda.get_device_name(0)}, torch {torch.__version__}, "
            f"CUDA {torch.version.cuda}"
        )
    print(
        f"config: {args.backbone}, {args.size} px, batch {args.batch} pairs, K={args.keypoints}, "
        f"2 agents, width {args.width}, all losses on\n"
    )
    data = synthetic_data(args.size, args.batch + 1, 2)
    print("| masking | precision | channels_last | median ms/step | pairs/s | peak MB |")
    print("|---|---|---|---|---|---|")
    for masking in ("none", "per_agent"):
        for precision in precisions:
            for cl in layouts:
                cfg = DiscoverConfig(
                    keypoints=args.keypoints,
                    image_size=args.size,
                    backbone=args.backbone,
                    width=args.width,
                    batch_size=args.batch,
                    masking=masking,
                    precision=precision,
                    channels_last=cl,
                    curriculum_epoch=0,
                    recon_loss="mse",
                )
                sec, peak = time_steps(cfg, data, device, args.steps, args.warmup)
                print(
                    f"| {masking} | {precision} | {cl} | {1000 * sec:.1f} | {args.batch / sec:.1f} | "
                    f"{peak:.0f} |"
                )


if __name__ == "__main__":
    main()
