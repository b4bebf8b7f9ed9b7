"""Keypoint overlays on a real fly video: B-KinD-multi (per-agent masking) against B-KinD.

Segments the video with the segment stage (``method: background``), trains each variant on the
masks of the first 80% of the frames at the same compute budget, and draws the keypoints of
test frames from the last 20% on the full frame. Also reports, on those test frames, the share of
keypoints that fall on their own agent's mask (B-KinD has no agents: any agent's mask counts).

    nice -n 10 .venv/bin/python benchmarks/discover_flies.py --steps 600 --threads 2
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from shared_data import flies  # benchmarks/ is on sys.path when run as a script

from bkind.project import Runner, load_project
from pipeline.masks import iter_masks
from pipeline.project_file import project_document, write_project_file
from pipeline.video import probe, read_frames
from stages.discover import STAGE as DISCOVER
from stages.discover import DiscoverConfig
from stages.discover.checkpoint import model_file
from stages.discover.data import VideoSource, build_training_data
from stages.discover.inference import load_model, predict
from stages.discover.plots import overlay_grid
from stages.discover.train import train
from stages.segment import STAGE as SEGMENT

VIDEO = flies() / "centered_pair_low_quality.mp4"


def segment(video: Path, workdir: Path) -> Path:
    """Run the segment stage on the whole video; returns its masks file."""
    workdir.mkdir(parents=True, exist_ok=True)
    project = write_project_file(
        workdir / "project.yaml",
        project_document(
            2,
            [{"id": "flies", "path": str(video), "split": "train"}],
            workdir="work",
            stages={"segment": {"method": "background"}},
        ),
    )
    p = load_project(project, stages=[SEGMENT, DISCOVER])
    Runner(p, [SEGMENT]).run()
    return p.workdir / "segment" / "flies.masks.parquet"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=VIDEO)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/discover_flies"))
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--steps", type=int, default=600, help="training steps per variant")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--keypoints", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    masks_all = segment(args.video, args.workdir)
    n = probe(args.video).n_frames
    split = int(0.8 * n)
    train_masks = args.workdir / "train.masks.parquet"
    table = pq.read_table(masks_all)
    pq.write_table(table.filter(table.column("frame").to_numpy() < split), train_masks)
    test_frames = np.linspace(split, n - 1, 4).round().astype(int)
    frames = read_frames(args.video, test_frames)
    labels_by_frame = dict(iter_masks(masks_all))
    labels = np.stack([labels_by_frame[int(f)] for f in test_frames])
    all_test = np.arange(split, n, 5)
    all_frames = read_frames(args.video, all_test)
    all_labels = np.stack([labels_by_frame[int(f)] for f in all_test])

    rows = []
    for masking in ("per_agent", "none"):
        cfg = DiscoverConfig(
            keypoints=args.keypoints,
            image_size=args.size,
            masking=masking,
            frame_gap=3,
            batch_size=8,
            steps=args.epochs * (args.steps // args.epochs),  # every step, on a CPU too
            steps_per_epoch=args.steps // args.epochs,
            curriculum_epoch=1,
            overlay_samples=4,
        )
        out = args.workdir / f"train_{masking}"
        data = build_training_data([VideoSource("flies", args.video, train_masks)], cfg, n_agents=2)
        data.fingerprint = f"flies-{split}"
        t0 = time.perf_counter()
        result = train(data, cfg, out)
        minutes = (time.perf_counter() - t0) / 60
        torch.save(model_file(result), out / "model.pt")
        model, config = load_model(out / "model.pt")
        pred = predict(model, config, frames, labels, n_agents=2)
        pts = [np.stack([pred["x"][i], pred["y"][i]], -1) for i in range(len(frames))]
        name = "bkind_multi" if masking == "per_agent" else "bkind"
        title = (
            f"{'B-KinD-multi (per-agent logit gating)' if masking == 'per_agent' else 'B-KinD (no masks)'}"
            f", K={args.keypoints}, {result.info['steps']} steps, test frames {', '.join(map(str, test_frames))}"
        )
        # zoom on the flies: the union of their masks in the drawn frames, plus a margin
        ys, xs = np.nonzero(labels.max(0))
        y0, x0 = max(0, ys.min() - 30), max(0, xs.min() - 30)
        y1, x1 = ys.max() + 31, xs.max() + 31
        masks = [np.stack([lab[y0:y1, x0:x1] == a for a in (1, 2)]) for lab in labels]
        overlay_grid(
            args.docs / f"discover_flies_{name}.png",
            [f[y0:y1, x0:x1] for f in frames],
            [q - (x0, y0) for q in pts],
            list(pred["present"]),
            masks,
            [pred["agents"]] * len(frames),
            title=title,
            cols=2,
            panel=4.5,
        )
        # share of keypoints on their own agent's mask (any agent's mask for B-KinD), test frames
        p = predict(model, config, all_frames, all_labels, n_agents=2)
        hits, total = 0, 0
        for i in range(len(all_test)):
            for j, a in enumerate(p["agents"]):
                if not p["present"][i, j]:
                    continue
                xs = np.clip(np.round(p["x"][i, j]).astype(int), 0, all_labels.shape[2] - 1)
                ys = np.clip(np.round(p["y"][i, j]).astype(int), 0, all_labels.shape[1] - 1)
                lab = all_labels[i][ys, xs]
                hits += int(((lab == a) if a > 0 else (lab > 0)).sum())
                total += len(xs)
        rows.append(
            (name, result.info["steps"], minutes, result.info["final_loss"], hits / max(total, 1))
        )
    print(
        f"\nvideo {args.video.name}: train frames < {split}, test frames >= {split}; "
        f"{args.size} px, K={args.keypoints}, batch 8, {args.threads} threads"
    )
    print("| variant | steps | train min | final train loss | test keypoints on own mask |")
    print("|---|---|---|---|---|")
    for name, steps, minutes, loss, share in rows:
        print(f"| {name} | {steps} | {minutes:.1f} | {loss:.4f} | {100 * share:.0f}% |")


if __name__ == "__main__":
    main()
