"""Peak memory of the predict stage on long videos, optionally beside another commit's.

Whether ``predict`` holds a video or streams it (issue 21) shows in its peak memory as the
video grows. For each ``--classifier`` this writes a toy project (the two 1,500-frame labelled
train videos of ``tests/stages/test_classify.py``, widened to ``--features`` columns: the three
toy features and random ones) with one test video per ``--frames`` length (the toy test video
tiled), whose features a stand-in features stage copies into the work folder in row groups of
``--row-group`` rows (0: one row group, as the features stage of commit d6f7059 writes it).
``classify`` trains once (two seeds), then ``predict`` runs for each test video in a process of
its own (``Runner.run(stage="predict", video=..., force=True)``): peak resident memory from
``os.wait4``, seconds from the manifest.

With ``--pair-with DIR`` (a checkout of another commit), that checkout does the same with its
own code in its own work folder, its runs alternate with this checkout's, and the table says
whether the two predict tables are identical.

    PYTHONPATH=. nice -n 5 .venv/bin/python benchmarks/predict_memory.py
        [--frames 3000 20000 108000] [--classifier conv1d gbm] [--features 431]
        [--row-group 4096] [--pair-with /tmp/old-checkout] [--workdir runs/predict_memory]

Each child process puts its checkout first on ``sys.path``, so it imports that checkout's
packages; the stand-in features stage is this file's :func:`toy_features` in both.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN_FRAMES = 1500
#: Training settings: small and fixed (training does not grow with the test videos).
CLASSIFY = {
    "conv1d": {"seeds": [42, 43], "epochs": 1, "channels": [16, 16, 16]},
    "gbm": {"classifier": "gbm", "seeds": [42, 43], "gbm_iterations": 10},
}


@dataclass(frozen=True)
class ToyFeaturesConfig:
    """The stand-in features stage: rows per row group of the features table (0: one)."""

    row_group: int = 0


def toy_features(ctx) -> None:
    """Stand-in features stage: ``toy/<video>.parquet`` into the work folder, in row groups."""
    import pandas as pd
    import pyarrow as pa

    df = pd.read_parquet(ctx.project.path.parent / "toy" / f"{ctx.video.id}.parquet")
    df["video_id"] = ctx.video.id
    table = pa.Table.from_pandas(df, preserve_index=False)
    rows = ctx.config.row_group or table.num_rows
    with ctx.table_writer("", row_group_rows=rows) as writer:
        writer.write(table)


def _stages():
    """The stand-in features stage, classify and predict of the checkout on ``sys.path``."""
    import pyarrow as pa

    from pipeline.stage import Artifact, Stage
    from stages.classify import STAGE as CLASSIFY_STAGE
    from stages.predict import STAGE as PREDICT

    schema = pa.schema([("video_id", pa.string()), ("frame", pa.int32())])
    features = Stage(
        name="features",
        upstream=(),
        per_video=True,
        config=ToyFeaturesConfig,
        artifacts=(Artifact("", schema, extra_columns=pa.float32()),),
        run="predict_memory:toy_features",
        code=("predict_memory",),
    )
    return [features, CLASSIFY_STAGE, PREDICT]


def prepare(folder: Path, classifier: str, frames: list[int], features: int, row_group: int):
    """Write the toy project in ``folder`` and train it (in the checkout on ``sys.path``)."""
    import numpy as np
    import pandas as pd
    import torch
    import yaml

    from bkind.project import Runner, load_project
    from tests.stages.test_classify import write_toy_project

    torch.set_num_threads(2)
    splits = ("train", "train") + ("test",) * len(frames)
    path = write_toy_project(folder, splits, TRAIN_FRAMES, CLASSIFY[classifier], labelled={0, 1})
    data = yaml.safe_load(path.read_text())
    data["stages"]["features"] = {"row_group": row_group}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    rng = np.random.default_rng(1)
    for i, n in enumerate([TRAIN_FRAMES, TRAIN_FRAMES, *frames]):
        toy = folder / "toy" / f"v{i}.parquet"
        df = pd.read_parquet(toy)
        df = pd.concat([df] * -(-n // len(df)), ignore_index=True).iloc[:n]
        df["frame"] = np.arange(n, dtype=np.int32)
        extra = rng.normal(size=(n, features - 3)).astype(np.float32)
        names = [f"f{j:03d}" for j in range(features - 3)]
        pd.concat([df, pd.DataFrame(extra, columns=names)], axis=1).to_parquet(toy)
    stages = _stages()[:2]  # features and classify: predict is measured on its own
    Runner(load_project(path, stages=stages), stages=stages, check_inputs=False).run()


def predict(folder: Path, video: str) -> None:
    """Run predict for one video of the project in ``folder``."""
    import torch

    from bkind.project import Runner, load_project

    torch.set_num_threads(2)
    stages = _stages()
    project = load_project(folder / "project.yaml", stages=stages)
    Runner(project, stages=stages, check_inputs=False).run("predict", video=video, force=True)


def child(checkout: Path, *args: str) -> tuple[float, float]:
    """This script in a child process with ``checkout``'s code: (peak MB, seconds)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(checkout), *args]
    env = {**os.environ, "PYTHONPATH": ""}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=checkout, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed")
    scale = 1024 if sys.platform != "darwin" else 1024 * 1024  # ru_maxrss: KB on Linux
    return usage.ru_maxrss / scale, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[3000, 20000, 108000])
    ap.add_argument("--classifier", nargs="+", choices=sorted(CLASSIFY), default=["conv1d", "gbm"])
    ap.add_argument("--features", type=int, default=431, help="feature columns (>= 3)")
    ap.add_argument("--row-group", type=int, default=4096, help="0: one row group")
    ap.add_argument("--pair-with", type=Path, help="a checkout of another commit")
    ap.add_argument("--workdir", type=Path, default=ROOT / "runs" / "predict_memory")
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "predict_memory.md"
    )
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        checkout, mode, folder, *rest = args.child
        sys.path[:0] = [checkout, str(Path(__file__).resolve().parent)]
        if mode == "prepare":
            prepare(
                Path(folder), rest[0], [int(n) for n in rest[1:]], args.features, args.row_group
            )
        else:
            predict(Path(folder), rest[0])
        return 0
    sys.path.insert(0, str(ROOT))
    import pyarrow.parquet as pq

    checkouts = {"this": ROOT}
    if args.pair_with:
        checkouts["pair"] = args.pair_with.resolve()
    frames = [str(n) for n in args.frames]
    rows = []
    for clf in args.classifier:
        folders = {k: args.workdir / k / clf for k in checkouts}
        for key, checkout in checkouts.items():
            print(f"[{key}] {clf}: writing and training the toy project", flush=True)
            child(checkout, "prepare", str(folders[key]), clf, *frames, *_opts(args))
        for i, n in enumerate(args.frames):
            video = f"v{i + 2}"
            row = {"classifier": clf, "frames": n}
            for key, checkout in checkouts.items():
                peak, _ = child(checkout, "predict", str(folders[key]), video)
                manifest = folders[key] / "work" / "predict" / f"{video}.manifest.json"
                row[key] = (peak, json.loads(manifest.read_text())["seconds"])
                print(f"[{key}] {clf} {n} frames: peak {peak:.0f} MB", flush=True)
            if args.pair_with:
                tables = [
                    pq.read_table(f / "work" / "predict" / f"{video}.parquet")
                    for f in folders.values()
                ]
                row["identical"] = tables[0].equals(tables[1])
            rows.append(row)
    text = _table(args, checkouts, rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


def _opts(args) -> list[str]:
    return ["--features", str(args.features), "--row-group", str(args.row_group)]


def _table(args, checkouts: dict[str, Path], rows: list[dict]) -> str:
    from benchmarks.machine import cpu_name

    head = ["classifier", "frames"]
    for key in checkouts:
        head += [f"{key}: peak MB", f"{key}: x shortest", f"{key}: predict s"]
    head += ["identical"] if args.pair_with else []
    lines = [
        f"predict peak memory, {date.today()}, {cpu_name()}; {args.features} features, "
        f"row groups of {args.row_group or 'all'} rows; this: {ROOT}"
        + (f"; pair: {args.pair_with}" if args.pair_with else ""),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        shortest = min(
            (q for q in rows if q["classifier"] == r["classifier"]), key=lambda q: q["frames"]
        )
        cells = [r["classifier"], str(r["frames"])]
        for key in checkouts:
            peak, seconds = r[key]
            cells += [f"{peak:.0f}", f"{peak / shortest[key][0]:.2f}", f"{seconds:.1f}"]
        cells += [str(r["identical"])] if args.pair_with else []
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
