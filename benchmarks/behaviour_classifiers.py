"""Behaviour classifiers side by side on ground-truth and discovered keypoints of the synthetic world.

For each world seed, ``bkind synth`` writes six videos (four train, two test) of two
identical mice. Each keypoint source is a project of its own on those videos (its own work
folder), and every classifier row re-runs only classify, predict and evaluate on that
source's cached features:

* ``gt``: the features stage reads the ground-truth keypoints (no segmentation or keypoint
  discovery, so only the classifier differs);
* ``discovered``: segment with its defaults, discover at a CPU budget (:data:`DISCOVER`:
  8 keypoints, frame gap 4, ``steps: 600``, the most ``steps: auto`` trains on a CPU), then
  heatmaps and features with their defaults; the source's first row also pays for these;
* ``masks``: the baseline a keypoint source must beat: segment with its defaults and the
  features stage's mask features only (area, centroid speed, elongation, centroid distance,
  relative orientation of the mask ellipses), no keypoint of any kind.

Prints one markdown row per source and classifier setting: MAP (mean +- std over the
classifier seeds, then mean +- std over worlds), macro F1, bout F1, the smallest
per-behaviour F1, the wall time of classify + predict + evaluate, a table of the wall time of
each source's upstream stages per world (discover separately) and, for the classifier with
the best MAP on ground truth, the ratio MAP(discovered) / MAP(gt). Every finished row is
appended to ``WORKDIR/results.jsonl`` as it ends, so ``--table`` prints the tables of what
has finished so far without running anything.

    nice -n 10 python benchmarks/behaviour_classifiers.py --worlds 0 1 2 [--frames 1800 --size 320]
        [--source gt discovered] [--rows NAME ...] [--table]
"""

from __future__ import annotations

import argparse
import json
import logging
from datetime import date
from pathlib import Path

import pandas as pd
import yaml
from machine import cpu_name  # benchmarks/ is on sys.path when run as a script

#: Classifier settings compared (name -> classify section); evaluate settings beside them.
#: The same rows run on every keypoint source.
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

#: The discover section of the ``discovered`` source: the demo's CPU settings (8 keypoints,
#: frame gap 4) at 600 steps, in 3 epochs of 200 (the real-fly CPU recipe's split; the
#: curriculum only gates losses that are off by default). ``--steps`` changes the budget.
DISCOVER: dict = {"keypoints": 8, "frame_gap": 4, "steps": 600, "steps_per_epoch": 200}

#: Stage sections of each keypoint source, below the classify and evaluate sections.
SOURCES: dict[str, dict[str, dict]] = {
    "gt": {"features": {"source": "gt", "mask_features": False}},
    "discovered": {"segment": {}, "discover": DISCOVER, "heatmaps": {}, "features": {}},
    # Keypoint columns off: the stage still reads the ground-truth keypoints (source: gt),
    # but makes no feature of them but their gap flags, constant 0 on ground truth.
    "masks": {
        "segment": {},
        "features": {
            "source": "gt",
            "positions": False,
            "speed": False,
            "distances": False,
            "angles": False,
            "mask_features": True,
        },
    },
}
#: Stage groups timed separately (the rest of a run is classify + predict + evaluate).
UPSTREAM = ("segment", "discover", "heatmaps", "features")


def world(root: Path, seed: int, frames: int, size: int) -> Path:
    """The synthetic project of one world seed (written once)."""
    from evaluation.synth import SynthConfig, make_dataset

    path = root / f"world{seed}" / "project.yaml"
    if path.is_file():
        return path
    cfg = SynthConfig(frames=frames, videos=6, test_videos=2, width=size, height=size, seed=seed)
    return make_dataset(path.parent, cfg)


def run_row(
    path: Path, source: str, classify: dict, evaluate: dict, discover: dict | None = None
) -> tuple[pd.DataFrame, dict[str, float]]:
    """Run one source's project of the world with these settings.

    Returns evaluate's metrics and the wall seconds of the stages that ran, per stage group
    (``segment``, ``discover``, ``heatmaps``, ``features`` and ``classify+`` for classify,
    predict and evaluate); a cached stage counts 0.
    """
    from bkind.project import Runner, load_project
    from pipeline.project_file import write_project_file

    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["workdir"] = f"work-{source}"
    stages = {k: dict(v) for k, v in SOURCES[source].items()}
    if discover and "discover" in stages:
        stages["discover"].update(discover)
    data["stages"] = {
        **stages,
        "classify": {"seeds": SEEDS, **classify},
        "evaluate": {"keypoints": False, "regression": False, **evaluate},
    }
    own = write_project_file(path.with_name(f"{source}.yaml"), data)
    manifests = Runner(load_project(own)).run()
    seconds = {k: 0.0 for k in (*UPSTREAM, "classify+")}
    for m in manifests:
        group = m["stage"] if m["stage"] in UPSTREAM else "classify+"
        seconds[group] += float(m["seconds"])
    metrics = pd.read_parquet(own.parent / data["workdir"] / "evaluate" / "metrics.parquet")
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


def load_results(path: Path, args: argparse.Namespace) -> pd.DataFrame:
    """The finished rows of ``results.jsonl`` for the worlds, sources, rows, frames and size
    of ``args`` (the last run of each)."""
    if not path.is_file():
        return pd.DataFrame()
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    df = pd.DataFrame(records)
    if df.empty:
        return df
    df = df[
        df.world.isin(args.worlds)
        & df.source.isin(args.source)
        & df.row.isin(args.rows)
        & (df.frames == args.frames)
        & (df["size"] == args.size)
    ]
    return df.drop_duplicates(["world", "source", "row"], keep="last")


def print_tables(df: pd.DataFrame, args: argparse.Namespace) -> None:
    """The markdown tables of the finished rows in ``df``."""
    done = sorted(int(w) for w in df.world.unique()) if len(df) else []
    print(
        f"\nBehaviour classifiers on {' and '.join(args.source)} keypoints; synthetic worlds "
        f"{done} (asked: {args.worlds}) of six {args.frames}-frame {args.size}x{args.size} videos "
        f"(four train, two test); classifier seeds {SEEDS}; discover {DISCOVER_RUN}; "
        f"{cpu_name()}, {date.today()}\n"
    )
    if df.empty:
        print("(nothing finished)")
        return
    print(
        "| source | classifier | worlds | MAP | MAP std over seeds (mean) | macro F1 | bout F1 "
        "| smallest F1 per world (behaviour) | classify+predict+evaluate s (mean) |"
    )
    print("|---|---|---|---|---|---|---|---|---:|")
    for source in args.source:
        for name in args.rows:
            sel = df[(df.source == source) & (df.row == name)].sort_values("world")
            if sel.empty:
                continue
            worst = ", ".join(f"{r.min_F1:.2f} ({r.worst})" for r in sel.itertuples())
            print(
                f"| {source} | {name} | {','.join(str(w) for w in sel.world)} | {pm(sel, 'MAP')} "
                f"| {sel.MAP_std.mean():.3f} | {pm(sel, 'F1')} | {pm(sel, 'bout_F1')} | {worst} "
                f"| {sel['classify+'].mean():.0f} |"
            )
    # Upstream stages: what each source's first row of a world ran (0 when cached).
    print("\n| source | world | segment s | discover s | heatmaps s | features s |")
    print("|---|---|---:|---:|---:|---:|")
    for (source, w), sel in df.groupby(["source", "world"], sort=True):
        up = sel[list(UPSTREAM)].sum()
        print(f"| {source} | {w} | " + " | ".join(f"{up[k]:.0f}" for k in UPSTREAM) + " |")
    if {"gt", "discovered"} <= set(df.source):
        gt = df[df.source == "gt"]
        best = gt.groupby("row").MAP.mean().idxmax()
        a = df[(df.source == "discovered") & (df.row == best)].set_index("world").MAP
        b = gt[gt.row == best].set_index("world").MAP
        both = a.index.intersection(b.index)
        if len(both):
            ratio = a[both] / b[both]
            per = ", ".join(f"world {w}: {ratio[w]:.3f}" for w in both)
            print(
                f"\nBest classifier on gt: {best}. MAP(discovered) / MAP(gt) = "
                f"{a[both].mean() / b[both].mean():.3f} (ratio of the means over worlds "
                f"{list(both)}; per world {per})"
            )
    if {"discovered", "masks"} <= set(df.source):
        # The claim keypoints must carry: more than the masks alone, world by world.
        print("\n| classifier | world | MAP discovered | MAP masks only | difference |")
        print("|---|---|---:|---:|---:|")
        for name in args.rows:
            a = df[(df.source == "discovered") & (df.row == name)].set_index("world").MAP
            b = df[(df.source == "masks") & (df.row == name)].set_index("world").MAP
            for w in a.index.intersection(b.index):
                print(f"| {name} | {w} | {a[w]:.3f} | {b[w]:.3f} | {a[w] - b[w]:+.3f} |")


DISCOVER_RUN = dict(DISCOVER)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--workdir", type=Path, default=Path("runs/behaviour_classifiers"))
    ap.add_argument("--source", nargs="+", choices=list(SOURCES), default=["gt"])
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    ap.add_argument(
        "--steps", type=int, default=DISCOVER["steps"], help="discover steps (discovered source)"
    )
    ap.add_argument(
        "--table", action="store_true", help="print the tables of the finished rows and stop"
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    DISCOVER_RUN.update(
        steps=args.steps, steps_per_epoch=min(DISCOVER["steps_per_epoch"], args.steps)
    )
    log_path = args.workdir / "results.jsonl"
    finished = load_results(log_path, args)
    if not finished.empty:
        # A row finished at these settings is not re-run (its stages would all be cached and
        # its wall times read 0): resume where an interrupted run stopped.
        same = finished.settings.map(lambda d: d == DISCOVER_RUN) | (finished.source == "gt")
        finished = finished[same]
    if not args.table:
        for seed in args.worlds:
            path = world(args.workdir, seed, args.frames, args.size)
            # Row by row, each on every source: the first row's figures of all sources come
            # first when a world is cut short.
            for name in args.rows:
                for source in args.source:
                    if (
                        not finished.empty
                        and (
                            (finished.world == seed)
                            & (finished.source == source)
                            & (finished.row == name)
                        ).any()
                    ):
                        print(f"world {seed} {source} {name}: finished before", flush=True)
                        continue
                    metrics, seconds = run_row(path, source, *ROWS[name], discover=DISCOVER_RUN)
                    rec = {"world": seed, "source": source, "row": name}
                    rec |= {**figures(metrics), **seconds}
                    rec |= {"frames": args.frames, "size": args.size, "settings": DISCOVER_RUN}
                    with log_path.open("a") as f:
                        f.write(json.dumps(rec) + "\n")
                    print(f"world {seed} {source} {name}: {rec}", flush=True)
    print_tables(load_results(log_path, args), args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
