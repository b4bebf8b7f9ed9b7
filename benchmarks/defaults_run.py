"""Wall time and results of ``bkind run`` at the defaults, against the whole training schedule.

Issue 21 asks that ``bkind run`` at the defaults on a new project of six 1800-frame videos at
320x320 (four train, two test) take at most 20 minutes on 2 cores, with MAP and %-MSE no
worse than with the defaults of when it was filed: discovery's and the classifier's whole
15-epoch schedules, which ``steps: auto`` still trains on a GPU. This benchmark makes that
world (``bkind synth ... --seed 7`` by default; no setting was chosen on it), segments it
once, and then runs the rest of the pipeline once per (variant, discovery seed):

* ``default``: ``stages: {discover: {seed: S}}``, everything else at its default;
* ``schedule``: the same, with ``discover: {steps: epochs x steps_per_epoch}`` (the
  whole schedule, read off the seed's ``default`` run) and ``classify: {steps: SCHEDULE}``
  when ``--classify-steps`` is given (the classifier's own comparison is in BENCHMARKS.md).

Every run is a project of its own under ``--workdir`` (the inputs and segment outputs copied
in, so only discover onwards runs); its stage times (the manifests' ``seconds``), MAP, %-MSE and
the mask centroid's %-MSE are appended to ``results.jsonl`` as each run ends, so an
interrupted benchmark keeps what it finished and a re-run skips those. The table (per run,
then mean +- std per variant) goes to ``benchmarks/results/defaults_run.md``.

Usage::

    nice -n 10 .venv/bin/python benchmarks/defaults_run.py [--seeds 0 1 2]
        [--variants default schedule] [--classify-steps 855]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import cpu_name  # noqa: E402
from pipeline.project_file import write_project_file  # noqa: E402
from stages.discover import DiscoverConfig  # noqa: E402

STAGES = ("discover", "heatmaps", "features", "classify", "predict", "evaluate")


def bkind(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "bkind", "-q", *args], check=True, cwd=ROOT)


def make_world(world: Path, args: argparse.Namespace) -> Path:
    """Write the synthetic world once and segment it; returns its project file."""
    project = world / "project.yaml"
    if not project.is_file():
        bkind(
            "synth", str(world), "--frames", str(args.frames), "--videos", "6",
            "--test-videos", "2", "--size", args.size, "--seed", str(args.world_seed),
        )  # fmt: skip
    bkind("run", str(project), "--until", "segment")
    return project


def stage_seconds(work: Path) -> dict[str, float]:
    """Seconds of each stage, summed over its per-video manifests."""
    out = {}
    for stage in ("segment", *STAGES):
        files = list((work / stage).glob("*manifest.json"))
        out[stage] = round(sum(json.loads(f.read_text())["seconds"] for f in files), 1)
    return out


def run_one(world_project: Path, name: str, stages: dict, workdir: Path) -> dict:
    """One pipeline run from discover on, in a project of its own; returns its record."""
    run_dir = workdir / name
    if run_dir.exists():
        shutil.rmtree(run_dir)
    doc = yaml.safe_load(world_project.read_text())
    doc["stages"] = stages
    project = write_project_file(run_dir / "project.yaml", doc)
    # A copy of the world's inputs under the same relative paths: the manifests name their
    # inputs by resolved path, and the copied segment outputs stay fresh only then.
    for folder in ("videos", "labels", "gt"):
        shutil.copytree(world_project.parent / folder, run_dir / folder, copy_function=shutil.copy2)
    # The segment outputs (stage settings identical) are copied, so the run starts at discover.
    shutil.copytree(world_project.parent / "work", run_dir / "work", copy_function=shutil.copy2)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    bkind("run", str(project))
    wall = time.perf_counter() - t0
    work = run_dir / "work"
    seconds = stage_seconds(work)
    info = json.loads((work / "evaluate" / "manifest.json").read_text())["info"]
    disc = json.loads((work / "discover" / "manifest.json").read_text())["info"]
    pct = {k.split("/", 1)[1]: v for k, v in info.items() if k.startswith("pct_mse/")}
    return {
        "run": name,
        "wall_s": round(wall, 1),
        "load_at_start": round(load, 2),
        "seconds": seconds,
        "discover_steps": disc["steps"],
        "steps_per_epoch": disc["steps_per_epoch"],
        "MAP_mean": info["MAP_mean"],
        "MAP_std": info["MAP_std"],
        "pct_mse": pct,
        "IDF1": info.get("IDF1"),
    }


def mean_std(values: list[float]) -> str:
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.3f} +- {a.std(ddof=1):.3f}" if len(a) > 1 else f"{a[0]:.3f} (n=1)"


def table(records: list[dict], args: argparse.Namespace) -> str:
    kinds = sorted({k for r in records for k in r["pct_mse"]})
    head = ["run", "discover steps", *STAGES, "wall s", "MAP (classifier seeds)"]
    head += [f"%-MSE {k}" for k in kinds]
    lines = [
        f"`bkind run` at the defaults against the whole schedule, {date.today()}, {cpu_name()}, "
        f"{os.cpu_count()} cores; world `bkind synth --frames {args.frames} --videos 6 "
        f"--test-videos 2 --size {args.size} --seed {args.world_seed}`, segmented once "
        f"({records[0]['seconds']['segment'] if records else '?'} s). Stage seconds from the "
        "manifests; MAP is the mean +- std over the classifier's seeds of that run.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in records:
        row = [r["run"], str(r["discover_steps"]), *(str(r["seconds"][s]) for s in STAGES)]
        row += [str(r["wall_s"]), f"{r['MAP_mean']:.3f} +- {r['MAP_std']:.3f}"]
        row += [f"{r['pct_mse'].get(k, float('nan')):.3f}" for k in kinds]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Mean +- std over discovery seeds:", ""]
    lines += ["| variant | runs | wall s | MAP | " + " | ".join(f"%-MSE {k}" for k in kinds) + " |"]
    lines.append("|" + "---|" * (4 + len(kinds)))
    for variant in dict.fromkeys(r["run"].split("-s")[0] for r in records):
        rs = [r for r in records if r["run"].split("-s")[0] == variant]
        row = [variant, str(len(rs)), mean_std([r["wall_s"] for r in rs])]
        row.append(mean_std([r["MAP_mean"] for r in rs]))
        row += [mean_std([r["pct_mse"][k] for r in rs if k in r["pct_mse"]]) for k in kinds]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--workdir", type=Path, default=ROOT / "runs" / "defaults_run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="discovery seeds")
    p.add_argument("--variants", nargs="+", default=["default", "schedule"])
    p.add_argument("--classify-steps", type=int, help="classifier steps of the schedule variant")
    p.add_argument("--frames", type=int, default=1800)
    p.add_argument("--size", default="320x320")
    p.add_argument("--world-seed", type=int, default=7)
    p.add_argument(
        "--set",
        type=json.loads,
        default={},
        help='stage settings for every run, as JSON (a smoke test: \'{"classify": {"steps": 5}}\')',
    )
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "defaults_run.md")
    args = p.parse_args(argv)

    args.workdir.mkdir(parents=True, exist_ok=True)
    world = make_world(args.workdir / "world", args)
    results = args.workdir / "results.jsonl"
    records = [json.loads(x) for x in results.read_text().splitlines()] if results.exists() else []
    done = {r["run"] for r in records}
    # Seed by seed, so that an interrupted benchmark has both variants of its first seeds.
    for seed in args.seeds:
        for variant in args.variants:
            name = f"{variant}-s{seed}"
            if name in done:
                continue
            stages = {k: dict(v) for k, v in args.set.items()}
            stages.setdefault("discover", {})["seed"] = seed
            if variant == "schedule":
                spe = next(
                    (r["steps_per_epoch"] for r in records if r["run"] == f"default-s{seed}"),
                    None,
                )
                if spe is None:
                    raise SystemExit(f"{name}: run default-s{seed} first (steps per epoch)")
                stages["discover"]["steps"] = (
                    stages["discover"].get("epochs", DiscoverConfig().epochs) * spe
                )
                if args.classify_steps:
                    stages.setdefault("classify", {})["steps"] = args.classify_steps
            record = run_one(world, name, stages, args.workdir)
            records.append(record)
            with results.open("a") as fh:
                fh.write(json.dumps(record) + "\n")
            text = table(records, args)
            args.out.write_text(text)
            print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
