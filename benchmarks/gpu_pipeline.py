"""GPU fast path: heatmaps-stage frames/s against decode-only frames/s, and discovery step time.

Goal: the model is not the bottleneck of the heatmaps stage, i.e. the stage runs at (nearly)
the rate at which the video and its masks can be decoded. The script

1. writes a synthetic two-mouse video (``evaluation.synth``), runs the real ``segment`` stage
   and two steps of the real ``discover`` stage (the weights' values do not change the cost of
   a forward pass);
2. measures decode-only frames/s (the stage's own input pipeline, :func:`paired_batches`,
   with nothing else), predict-only frames/s (the model, with its preprocessing, on one
   decoded batch kept in memory) and the heatmaps stage's frames/s (its own figure, model
   loading excluded) under several settings: no prefetch / fp32 / contiguous layout, then the
   fast path step by step (prefetch thread, channels_last, bf16, torch.compile);
3. times the discovery training step fp32 against bf16 autocast with
   ``benchmarks/gpu_discover.py``'s timing loop (the stage's own step code).

Usage::

    .venv/bin/python benchmarks/gpu_pipeline.py                      # on a CUDA machine
    nice -n 10 .venv/bin/python benchmarks/gpu_pipeline.py --cpu-smoke   # anywhere, ~1 min

``--cpu-smoke`` runs a tiny configuration on the CPU (fp32 only, no compile) to check the
script itself; its figures say nothing about a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import sys
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from machine import cpu_name  # noqa: E402  (benchmarks/ is on sys.path above)

log = logging.getLogger("gpu_pipeline")


def prepare(out: Path, args: argparse.Namespace, device: str) -> Path:
    """A segmented synthetic project with a (briefly) trained discovery model."""
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.project_file import write_project_file

    data_dir = out / "data"
    path = make_dataset(
        data_dir,
        SynthConfig(frames=args.frames, videos=2, width=args.width, height=args.height, seed=0),
    )
    data = yaml.safe_load(path.read_text())
    data["device"] = device
    data["workdir"] = "work"
    data["stages"] = {
        "discover": {
            "backbone": args.backbone,
            "width": args.model_width,
            "image_size": args.image_size,
            "keypoints": args.keypoints,
            "epochs": 1,
            "steps_per_epoch": 2,
            "batch_size": 2,
            "overlay_samples": 1,
            "recon_loss": "mse",
        },
        "heatmaps": {"batch_size": args.batch},
    }
    write_project_file(path, data)
    Runner(load_project(path)).run(until="discover")
    return path


def decode_fps(video: Path, masks: Path, batch: int) -> float:
    """Frames/s of the stage's input pipeline alone (frames and label maps, batched).

    The second of two passes: the first warms the page cache, as the stage runs find it.
    """
    from stages.heatmaps.run import paired_batches

    for _ in range(2):
        t0 = time.perf_counter()
        n = sum(len(f) for f, _, _ in paired_batches(video, masks, batch))
        seconds = time.perf_counter() - t0
    return n / seconds


def predict_fps(project, cfg, video, masks: Path, device: str, repeats: int) -> float:
    """Frames/s of the model (with its preprocessing) on one decoded batch held in memory."""
    import pyarrow.parquet as pq
    import torch

    from stages.discover.inference import load_model, predict, select_tracks, tracks_by_frame
    from stages.heatmaps.run import autocast_dtype, paired_batches, prepare_model

    model, mcfg = load_model(project.workdir / "discover" / "model.pt", device)
    model = prepare_model(model, device, cfg)
    dtype = autocast_dtype(cfg.precision, device)
    frames, images, labels = next(iter(paired_batches(video, masks, cfg.batch_size)))
    tracks = None
    if mcfg.get("input") == "crop" and mcfg.get("align") == "heading":
        # Heading-aligned crops need the segment tracks, as in the heatmaps stage.
        table = pq.read_table(masks.with_name(masks.name.replace(".masks.", ".tracks.")))
        tracks = select_tracks(tracks_by_frame(table, project.agents), frames)
    times = []
    with (
        torch.inference_mode(),
        torch.autocast(device_type="cuda", dtype=dtype, enabled=dtype is not None),
    ):
        for i in range(repeats + 2):
            t0 = time.perf_counter()
            predict(model, mcfg, images, labels, project.agents, tracks=tracks)
            if device == "cuda":
                torch.cuda.synchronize()
            if i >= 2:  # warm-up: cudnn autotuning, compilation
                times.append(time.perf_counter() - t0)
    return len(images) / statistics.median(times)


def stage_run(project, base_cfg, video, **overrides) -> dict:
    """Run the heatmaps stage function for ``video`` with ``overrides``; its ctx.info."""
    from pipeline.stage import StageContext
    from stages import STAGES
    from stages.heatmaps.run import run

    by_name = {st.name: st for st in STAGES}
    cfg = dataclasses.replace(base_cfg, **overrides)
    ctx = StageContext(project, by_name["heatmaps"], cfg, by_name, video, [video])
    t0 = time.perf_counter()
    run(ctx)
    return {**ctx.info, "wall": time.perf_counter() - t0}


def discovery_steps(args: argparse.Namespace, device: str, precisions: list[str]) -> list[str]:
    """Markdown rows: median ms per training step for each precision (gpu_discover's loop)."""
    from gpu_discover import synthetic_data, time_steps

    from stages.discover import DiscoverConfig
    from stages.discover.train import amp_dtype

    data = synthetic_data(args.image_size, args.discover_batch + 1, 2)
    rows = []
    for precision in precisions:
        cfg = DiscoverConfig(
            keypoints=args.keypoints,
            image_size=args.image_size,
            backbone=args.backbone,
            width=args.model_width,
            batch_size=args.discover_batch,
            masking="per_agent",
            precision=precision,
            channels_last=True,
            curriculum_epoch=0,
            recon_loss="mse",
        )
        sec, peak = time_steps(cfg, data, device, args.steps, args.warmup)
        used = amp_dtype(precision, device)
        rows.append(
            f"| {precision} | {str(used).replace('torch.', '') if used else 'fp32'} | "
            f"{1000 * sec:.1f} | {args.discover_batch / sec:.1f} | {peak:.0f} |"
        )
    return rows


def machine(device: str) -> str:
    import torch

    if device == "cuda":
        return (
            f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}, CUDA {torch.version.cuda}"
        )
    cpu = cpu_name()
    return f"CPU only ({cpu}), {torch.get_num_threads()} torch thread(s), torch {torch.__version__}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny config on the CPU")
    ap.add_argument("--frames", type=int, default=2000, help="frames of the benchmark video")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--backbone", default="resnet50")
    ap.add_argument("--model-width", type=float, default=1.0, help="discover width (small net)")
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--keypoints", type=int, default=10)
    ap.add_argument("--batch", type=int, default=64, help="heatmaps batch size")
    ap.add_argument("--discover-batch", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20, help="timed discovery steps")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=10, help="timed predict-only batches")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    ap.add_argument("--out", type=Path, default=Path("/tmp/gpu-pipeline-bench"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    import torch

    if args.cpu_smoke:
        device = "cpu"
        torch.set_num_threads(1)
        args.frames, args.width, args.height = 60, 96, 80
        args.backbone, args.model_width, args.image_size, args.keypoints = "small", 0.125, 64, 4
        args.batch, args.discover_batch, args.steps, args.warmup, args.repeats = 8, 2, 2, 1, 2
        precisions, compile_rows = ["fp32", "bf16"], False
    else:
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device visible; use --cpu-smoke to check the script on a CPU")
        device = "cuda"
        torch.backends.cudnn.benchmark = True
        precisions = ["fp32", "bf16"] if torch.cuda.is_bf16_supported() else ["fp32"]
        compile_rows = not args.no_compile

    from bkind.project import load_project
    from pipeline.config import stage_config
    from stages import STAGES

    path = prepare(args.out, args, device)
    project = load_project(path)
    video = next(v for v in project.videos if v.split == "train")
    masks = project.workdir / "segment" / f"{video.id}.masks.parquet"
    base = stage_config(project, next(st for st in STAGES if st.name == "heatmaps"))

    print(f"Device: {machine(device)}. Date: {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}.")
    print(
        f"Video: synthetic two mice, {args.frames} frames of {args.width}x{args.height}; model "
        f"{args.backbone} (width {args.model_width}), {args.image_size} px, K={args.keypoints}, "
        f"2 agents; heatmaps batch {args.batch}.\n"
    )
    dec = decode_fps(video.path, masks, args.batch)
    settings = [
        (
            "plain: no prefetch, fp32, contiguous",
            dict(prefetch=0, precision="fp32", channels_last=False),
        ),
        ("+ prefetch thread (2 batches)", dict(prefetch=2, precision="fp32", channels_last=False)),
        ("+ channels_last", dict(prefetch=2, precision="fp32", channels_last=True)),
    ]
    if "bf16" in precisions:
        settings.append(("+ bf16 autocast", dict(prefetch=2, precision="bf16", channels_last=True)))
    if compile_rows:
        settings.append(
            (
                "+ torch.compile (compile time included)",
                dict(prefetch=2, precision=precisions[-1], channels_last=True, compile=True),
            )
        )
    print(
        "| heatmaps setting | precision used | channels_last used | stage frames/s | "
        "predict-only frames/s | decode-only frames/s | input wait s | stage wall s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, over in settings:
        cfg = dataclasses.replace(base, **over)
        pred = predict_fps(project, cfg, video.path, masks, device, args.repeats)
        info = stage_run(project, base, video, **over)
        print(
            f"| {name} | {info['precision']} | {info['channels_last']} | "
            f"{info['frames_per_second']:.1f} | {pred:.1f} | "
            f"{dec:.1f} | {info['input_wait_seconds']:.2f} | {info['wall']:.1f} |"
        )
    print(
        f"\nDiscovery training step: {args.backbone}, {args.image_size} px, batch "
        f"{args.discover_batch} pairs, K={args.keypoints}, 2 agents, per_agent masking, all losses, "
        f"channels_last; median of {args.steps} steps after {args.warmup} warm-up.\n"
    )
    print("| precision asked | precision used | median ms/step | pairs/s | peak MB |")
    print("|---|---|---|---|---|")
    for row in discovery_steps(args, device, precisions):
        print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
