"""Speed of the 1D-conv behaviour classifier (CalMS21 configuration) on this machine.

Trains for a few epochs on random features with the default architecture (window +-100 frames
at stride 2, channels 128/64/32, batch 128) and prints a markdown table of seconds per epoch,
training throughput and prediction throughput, for each number of features.

    python benchmarks/classifier.py --frames 20000 --features 32 128 --threads 1
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from classifiers.conv1d import Conv1DParams, train_conv1d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="train frames (split over 4 videos)")
    ap.add_argument("--features", type=int, nargs="+", default=[32, 128])
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    params = Conv1DParams(epochs=args.epochs)
    print(
        f"1D-conv classifier, {platform.processor() or platform.machine()}, "
        f"{args.threads} thread(s), device {args.device}, torch {torch.__version__}, "
        f"window +-{params.window} stride {params.stride}, channels {params.channels}, "
        f"batch {params.batch_size}\n"
    )
    print("| frames | features | s / epoch | train frames / s | predict frames / s |")
    print("|---:|---:|---:|---:|---:|")
    per_video = args.frames // 4
    for n_feat in args.features:
        x = [rng.normal(size=(per_video, n_feat)).astype(np.float32) for _ in range(4)]
        y = [rng.integers(0, 4, size=per_video) for _ in range(4)]
        clf = train_conv1d(x, y, 4, params, seed=0, device=args.device)
        # the first epoch includes one-off allocation; report the later ones
        epoch_s = float(np.mean([h["seconds"] for h in clf.history[1:] or clf.history]))
        t0 = time.perf_counter()
        clf.predict_proba(x, device=args.device)
        pred_s = time.perf_counter() - t0
        n = per_video * 4
        print(f"| {n} | {n_feat} | {epoch_s:.1f} | {n / epoch_s:.0f} | {n / pred_s:.0f} |")


if __name__ == "__main__":
    main()
