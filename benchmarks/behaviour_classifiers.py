"""Behaviour classifiers side by side on ground-truth keypoints of the synthetic world.

For each world seed, ``bkind synth`` writes six videos (four train, two test) of two
identical mice; the features stage reads their ground-truth keypoints (no segmentation or
keypoint discovery, so only the classifier differs), and each row re-runs only classify and
evaluate on the same cached features. Prints one markdown row per classifier setting: MAP
(mean +- std over the classifier seeds, then mean +- std over worlds), macro F1, bout F1, the
smallest per-behaviour F1 and the wall time of the run (the first row of a world also
computes the features).

    nice -n 10 python benchmarks/behaviour_classifiers.py --worlds 0 1 2 [--frames 1800 --size 320]
"""

from __future__ import annotations

import argparse
import logging
import time
from datetime import date
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from machine import cpu_name  # benchmarks/ is on sys.path when run as a script

#: Classifier settings compared (name -> classify section); evaluate settings beside them.
ROWS: dict[str, tuple[dict, dict]] = {
    "conv1d (demo CPU settings)": ({"epochs": 8, "channels": [32, 32, 32]}, {}),
    "conv1d, balanced, validation 0.2": (
        {"epochs": 8, "channels": [32, 32, 32], "class_weight": "balanced", "validation": 0.2},
        {},
    ),
    "gbm": ({"classifier": "gbm"}, {}),
    "gbm, validation 0.2": ({"classifier": "gbm", "validation": 0.2}, {}),
    "gbm, validation 0.2, min_bout 5": ({"classifier": "gbm", "validation": 0.2}, {"min_bout": 5}),
}
SEEDS = [42, 43, 44]


def world(root: Path, seed: int, frames: int, size: int) -> Path:
    """The synthetic project of one world seed (written once)."""
    from evaluation.synth import SynthConfig, make_dataset

    path = root / f"world{seed}" / "project.yaml"
    if path.is_file():
        return path
    cfg = SynthConfig(frames=frames, videos=6, test_videos=2, width=size, height=size, seed=seed)
    return make_dataset(path.parent, cfg)


def run_row(path: Path, classify: dict, evaluate: dict) -> tuple[pd.DataFrame, float]:
    """Run the project with these settings; return evaluate's metrics and classify's seconds."""
    from bkind.project import Runner, load_project
    from pipeline.project_file import write_project_file

    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["stages"] = {
        "features": {"source": "gt", "mask_features": False},
        "classify": {"seeds": SEEDS, **classify},
        "evaluate": {"keypoints": False, "regression": False, **evaluate},
    }
    write_project_file(path, data)
    t0 = time.perf_counter()
    Runner(load_project(path)).run()
    seconds = time.perf_counter() - t0
    metrics = pd.read_parquet(path.parent / data["workdir"] / "evaluate" / "metrics.parquet")
    return metrics, seconds


def figures(m: pd.DataFrame) -> dict[str, float]:
    def one(metric: str, behaviour: str | None = None) -> float:
        sel = m[(m.metric == metric) & m.seed.isna()]
        sel = sel[sel.behaviour.isna()] if behaviour is None else sel[sel.behaviour == behaviour]
        return float(sel.value.iloc[0]) if len(sel) else float("nan")

    f1 = m[(m.metric == "F1_mean") & m.behaviour.notna() & (m.behaviour != "other")]
    return {
        "MAP": one("MAP_mean"),
        "MAP_std": one("MAP_std"),
        "F1": one("F1_macro_mean"),
        "bout_F1": one("bout_F1_macro_mean"),
        "min_F1": float(f1.value.min()),
        "worst": str(f1.loc[f1.value.idxmin(), "behaviour"]),
    }


def pm(df: pd.DataFrame, col: str) -> str:
    """Mean +- std over the worlds (the mean alone for one world)."""
    if len(df) < 2:
        return f"{df[col].mean():.3f}"
    return f"{df[col].mean():.3f} +- {df[col].std(ddof=1):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--workdir", type=Path, default=Path("runs/behaviour_classifiers"))
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    results: dict[str, list[dict]] = {name: [] for name in args.rows}
    for seed in args.worlds:
        path = world(args.workdir, seed, args.frames, args.size)
        for name in args.rows:
            metrics, seconds = run_row(path, *ROWS[name])
            results[name].append({**figures(metrics), "seconds": seconds})
            print(f"world {seed} {name}: {results[name][-1]}", flush=True)
    print(
        f"\nBehaviour classifiers on ground-truth keypoints, {len(args.worlds)} synthetic worlds "
        f"(seeds {args.worlds}) of six {args.frames}-frame {args.size}x{args.size} videos (four "
        f"train, two test), classifier seeds {SEEDS}; {cpu_name()}, {date.today()}\n"
    )
    print("| classifier | MAP | macro F1 | bout F1 | smallest F1 (behaviour) | run s |")
    print("|---|---|---|---|---|---:|")
    for name, rows in results.items():
        df = pd.DataFrame(rows)

        worst = ", ".join(f"{r.min_F1:.2f} ({r.worst})" for r in df.itertuples())
        print(
            f"| {name} | {pm(df, 'MAP')} | {pm(df, 'F1')} | {pm(df, 'bout_F1')} | {worst} | {np.mean(df.seconds):.0f} |"
        )


if __name__ == "__main__":
    main()
