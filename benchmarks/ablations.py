"""The B-KinD-multi paper's comparison tables on one project: one setting varied per row.

    python benchmarks/ablations.py PROJECT.yaml [--table all|segmentation,target,...]
                                   [--steps N] [--epochs E] [--seeds 42,43,...]
                                   [--sizes 64,128] [--out DIR] [--dataset calms21|flyvsfly]
                                   [--set STAGE.KEY=VALUE ...]

Tables (:data:`TABLES`) and the setting each row changes against the project's own:

``segmentation``
    ``segment.tracking``: the tracked masks, or frame-by-frame masks with no temporal model
    (the paper's SAM-Track row; :mod:`stages.segment.framewise`).
``target``
    ``discover.target``: the structural difference, frame t+T itself, or frame t+T inside
    each agent's box (the paper's Image Recon. and Image Recon. bbox rows).
``inputs``
    ``features.inputs``: the classifier sees keypoint coordinates only, + confidence,
    + covariance (needs behaviour labels on the test videos; skipped otherwise).
``losses``
    ``discover.separation_weight`` / ``equivariance_weight``: reconstruction only,
    + separation (0.05, B-KinD's), + equivariance (1.0), both; the two extra losses switch on
    at ``--curriculum-epoch`` (the paper's curriculum, scaled to the budget's epochs).
``image_size``
    ``discover.image_size``: one row per ``--sizes`` entry (the CPU-sized 64 px crops by
    default; 128 / 256 px where the budget allows).

Every row runs in its own work directory under ``--out`` (default ``runs/ablations`` beside
the project file), named by a hash of its resolved stage settings, so rows whose settings
agree (the project's own row appears in several tables) run once, and a re-run resumes
where it stopped. The project's own settings run first (the *base* row); before a row runs,
the upstream stage folders it shares with the base are copied into its work directory
(segment for the discovery rows; segment, discover and heatmaps for the classifier-input
rows), and the runner's freshness check then re-runs only what the row changed.

``--steps`` is the discovery budget per row (``--epochs`` epochs of ``steps / epochs``
steps; without it the project's own); ``--seeds`` the classifier seeds. Each row prints the
keypoint-regression %-MSE on the test videos with the mask-centroid baseline beside it, the
MAP (mean +- std over the classifier seeds) when the project has labels, the wall time
(from the stage manifests) of the stages the row computed itself and of those it shares
with the base run, the budget, and the paper's figure where DESIGN.md has one
for that row: the paper's headline numbers are of its full method (tracked masks,
structural difference, both losses, 256 px), so only those rows get one, for scale; the
paper's per-ablation figures are not in DESIGN.md and are not made up here. The rows are
also written to ``ablations.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from paper_protocol import PAPER, fmt, parse_sets  # noqa: E402

log = logging.getLogger("ablations")


@dataclass(frozen=True)
class Row:
    """One row of a table: a label, the stage settings it changes, and the paper's figure key."""

    label: str
    changes: dict[str, dict[str, Any]]
    paper: bool = False  # the paper's full method in this table's dimension


@dataclass(frozen=True)
class Table:
    """A named table: its rows and the base stages each row may take from the base run."""

    name: str
    rows: tuple[Row, ...]
    reuse: tuple[str, ...]
    needs_labels: bool = False


SEPARATION, EQUIVARIANCE = 0.05, 1.0  # B-KinD's weights


def tables(sizes: list[int], curriculum_epoch: int) -> dict[str, Table]:
    """The tables, with the image sizes and the losses' curriculum epoch of this run."""

    def losses(sep: float, eq: float) -> dict[str, dict[str, Any]]:
        d: dict[str, Any] = {"separation_weight": sep, "equivariance_weight": eq}
        if sep or eq:  # the curriculum matters only to the extra losses
            d["curriculum_epoch"] = curriculum_epoch
        return {"discover": d}

    return {
        "segmentation": Table(
            "segmentation",
            (
                Row("tracked", {"segment": {"tracking": True}}, paper=True),
                Row("frame-by-frame", {"segment": {"tracking": False}}),
            ),
            reuse=(),
        ),
        "target": Table(
            "target",
            (
                Row("structural difference", {"discover": {"target": "structure"}}, paper=True),
                Row("image", {"discover": {"target": "image"}}),
                Row("image in bbox", {"discover": {"target": "image_bbox"}}),
            ),
            reuse=("segment",),
        ),
        "inputs": Table(
            "inputs",
            (
                Row("pose", {"features": {"inputs": "pose"}}),
                Row("+conf", {"features": {"inputs": "pose_conf"}}),
                Row("+cov", {"features": {"inputs": "pose_conf_cov"}}),
            ),
            reuse=("segment", "discover", "heatmaps"),
            needs_labels=True,
        ),
        "losses": Table(
            "losses",
            (
                Row("reconstruction only", losses(0.0, 0.0)),
                Row("+ separation", losses(SEPARATION, 0.0)),
                Row("+ equivariance", losses(0.0, EQUIVARIANCE)),
                Row("both", losses(SEPARATION, EQUIVARIANCE), paper=True),
            ),
            reuse=("segment",),
        ),
        "image_size": Table(
            "image_size",
            tuple(Row(f"{s} px", {"discover": {"image_size": s}}, paper=s == 256) for s in sizes),
            reuse=("segment",),
        ),
    }


@dataclass
class Result:
    """What one row measured."""

    table: str
    row: str
    settings: str
    workdir: str
    steps: int | None
    pct_mse: float | None = None
    centroid: float | None = None
    map_mean: float | None = None
    map_std: float | None = None
    seeds: int = 0
    seconds: float = 0.0  # the stages the row computed itself
    shared_seconds: float = 0.0  # the stages it took from the base run
    ran: list[str] = field(default_factory=list)
    paper_pct_mse: float | None = None
    paper_map: float | None = None


def merge(*parts: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Stage sections merged left to right (later settings win)."""
    out: dict[str, dict[str, Any]] = {}
    for part in parts:
        for stage, values in part.items():
            out.setdefault(stage, {}).update(values)
    return out


def budget(steps: int | None, epochs: int) -> dict[str, dict[str, Any]]:
    """The discovery budget as stage settings (empty: the project's own).

    ``epochs`` epochs of ``ceil(steps / epochs)`` steps, set as a number of ``steps`` so that
    a CPU runs them all (``steps: auto`` stops at 600 there).
    """
    if steps is None:
        return {}
    epochs = max(1, min(epochs, steps))
    per_epoch = math.ceil(steps / epochs)
    return {"discover": {"steps": epochs * per_epoch, "steps_per_epoch": per_epoch}}


def trained_steps(workdir: Path) -> int | None:
    """The discovery steps a row's model trained (its discover manifest), if it has one."""
    path = workdir / "discover" / "manifest.json"
    return json.loads(path.read_text())["info"]["steps"] if path.is_file() else None


def resolved(project) -> dict[str, dict[str, Any]]:
    """Every stage's resolved settings (defaults filled in) as JSON values: what identifies a run."""
    from pipeline.config import config_dict, stage_config
    from stages import STAGES

    settings = {s.name: config_dict(stage_config(project, s)) for s in STAGES}
    return json.loads(json.dumps(settings, default=str))  # tuples as lists, as read back


def row_key(settings: dict[str, dict[str, Any]]) -> str:
    """A short stable name for a row's work directory."""
    from pipeline.store import canonical_json, hash_text

    return hash_text(canonical_json(settings))[:12]


def copy_stage(src: Path, dst: Path) -> bool:
    """Copy a stage folder of another work directory (modification times kept, so the
    runner's size-and-mtime fast path recognises the files); ``False`` if there is none."""
    if not (src / "manifest.json").is_file() and not any(src.glob("*.manifest.json")):
        return False
    tmp = dst.with_name(f".{dst.name}.copying")  # renamed when complete
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, copy_function=shutil.copy2)
    tmp.rename(dst)
    return True


def write_json(path: Path, value: Any) -> None:
    """Write ``value`` as JSON atomically."""
    from pipeline.store import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(value, indent=1, default=str))


def run_row(
    project,
    changes: dict[str, dict[str, Any]],
    out: Path,
    base: Path | None,
    reuse: tuple[str, ...],
) -> tuple[Path, list[str], float, float, dict[str, dict]]:
    """Run one row's project in its own work directory.

    Returns its work directory, the stages it computed itself and their seconds, the seconds
    of the stages it shares with the base run, and its resolved settings.
    """
    from bkind.project import Runner

    stages = merge(project.stages, changes)
    settings = resolved(dataclasses.replace(project, stages=stages))
    workdir = out / row_key(settings)
    row_project = dataclasses.replace(project, stages=stages, workdir=workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    write_json(workdir / "row.json", {"stages": stages})
    if base is not None and base != workdir:
        base_settings = json.loads((base / "settings.json").read_text())
        for name in reuse:
            # A table's reuse list runs from the first stage down (segment, discover,
            # heatmaps), so a stage is copied only with its upstream stages; one whose
            # settings differ would be stale anyway. The runner's freshness check decides.
            if settings.get(name) == base_settings.get(name) and not (workdir / name).exists():
                if copy_stage(base / name, workdir / name):
                    log.info("%s: %s copied from the base run", workdir.name, name)
    write_json(workdir / "settings.json", settings)
    Runner(row_project).run()
    ran, seconds, shared = stage_seconds(workdir, base)
    return workdir, ran, seconds, shared, settings


def stage_seconds(workdir: Path, base: Path | None) -> tuple[list[str], float, float]:
    """The stages a row computed itself, their seconds, and the seconds of those it shares.

    Read from the stage manifests, so a re-run of the table reports the same: a manifest
    that is the base run's (copied, same finish time) is shared, every other one the row's own.
    """
    own: set[str] = set()
    seconds = shared = 0.0
    for path in sorted(workdir.glob("*/*manifest.json")):
        man = json.loads(path.read_text())
        donor = None if base is None or base == workdir else base / path.relative_to(workdir)
        if donor is not None and donor.is_file():
            if json.loads(donor.read_text()).get("finished") == man.get("finished"):
                shared += float(man.get("seconds", 0.0))
                continue
        own.add(man["stage"])
        seconds += float(man.get("seconds", 0.0))
    return sorted(own), seconds, shared


def read_metrics(workdir: Path) -> dict[str, float]:
    """Headline test metrics of a row (no behaviour, no seed): metric -> value."""
    import pandas as pd

    path = workdir / "evaluate" / "metrics.parquet"
    if not path.is_file():
        return {}
    m = pd.read_parquet(path)
    head = m[m["behaviour"].isna() & m["seed"].isna() & (m["split"] == "test")]
    return dict(zip(head["metric"], head["value"], strict=True))


def has_labels(project) -> bool:
    """The project's test videos carry behaviour labels (so MAP can be measured)."""
    return any(v.labels is not None for v in project.split("test"))


def _number(x: Any) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def ablations(
    project_path: Path,
    names: list[str],
    out: Path,
    overrides: dict[str, dict],
    steps: int | None = None,
    epochs: int = 3,
    seeds: list[int] | None = None,
    sizes: list[int] | None = None,
    curriculum_epoch: int = 1,
    dataset: str | None = None,
) -> list[Result]:
    """Run the named tables (module docstring); returns one result per row."""
    from bkind.project import load_project

    project = load_project(project_path)
    common = merge(overrides, budget(steps, epochs))
    if seeds:
        common = merge(common, {"classify": {"seeds": list(seeds)}})
    project = dataclasses.replace(project, stages=merge(project.stages, common))
    all_tables = tables(sizes or [64, 128], curriculum_epoch)
    labelled = has_labels(project)
    paper = PAPER.get(dataset or "", {})
    base = run_row(project, {}, out, None, ())[0]
    log.info("base run: %s", base)
    results = []
    for name in names:
        table = all_tables[name]
        if table.needs_labels and not labelled:
            log.warning("table %s: the test videos have no behaviour labels; skipped", name)
            continue
        for row in table.rows:
            workdir, ran, seconds, shared, settings = run_row(
                project, row.changes, out, base, table.reuse
            )
            metrics = read_metrics(workdir)
            results.append(
                Result(
                    table=name,
                    row=row.label,
                    settings=", ".join(
                        f"{s}.{k}={v}" for s, kv in row.changes.items() for k, v in kv.items()
                    ),
                    workdir=str(workdir),
                    steps=trained_steps(workdir),
                    pct_mse=_number(metrics.get("pct_mse/keypoints")),
                    centroid=_number(metrics.get("pct_mse/mask_centroid")),
                    map_mean=_number(metrics.get("MAP_mean")),
                    map_std=_number(metrics.get("MAP_std")),
                    seeds=len(settings["classify"]["seeds"]) if labelled else 0,
                    seconds=round(seconds, 1),
                    shared_seconds=round(shared, 1),
                    ran=ran,
                    paper_pct_mse=paper.get("pct_mse", {}).get("bkind-multi")
                    if row.paper
                    else None,
                    paper_map=paper.get("MAP", {}).get("bkind-multi") if row.paper else None,
                )
            )
            log.info("%s / %s: %s", name, row.label, results[-1])
    write_json(out / "ablations.json", [dataclasses.asdict(r) for r in results])
    return results


def print_tables(results: list[Result], out=None) -> None:
    """One markdown table per ablation table (to ``out``, default stdout)."""
    out = out if out is not None else sys.stdout
    for name in dict.fromkeys(r.table for r in results):
        rows = [r for r in results if r.table == name]
        print(f"\n### {name}\n", file=out)
        print(
            "| row | %-MSE | mask-centroid %-MSE | MAP (mean +- std, seeds) "
            "| wall s (own + shared) | stages run by the row | budget (steps) "
            "| paper %-MSE / MAP |",
            file=out,
        )
        print("|---|---|---|---|---|---|---|---|", file=out)
        for r in rows:
            cls = (
                "-" if r.map_mean is None else f"{fmt(r.map_mean)} +- {fmt(r.map_std)} ({r.seeds})"
            )
            paper = (
                "-"
                if r.paper_pct_mse is None and r.paper_map is None
                else f"{fmt(r.paper_pct_mse)} / {fmt(r.paper_map)}"
            )
            print(
                f"| {r.row} | {fmt(r.pct_mse, 4)} | {fmt(r.centroid, 4)} | {cls} "
                f"| {r.seconds:.0f} + {r.shared_seconds:.0f} "
                f"| {', '.join(r.ran) or 'none'} "
                f"| {'project' if r.steps is None else r.steps} | {paper} |",
                file=out,
            )


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from exc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("project", type=Path, help="a project.yaml (e.g. made by bkind import)")
    parser.add_argument(
        "--table",
        default="all",
        help=f"comma-separated tables, or all (default): {', '.join(tables([64], 1))}",
    )
    parser.add_argument(
        "--steps", type=int, help="discovery steps per row (default: the project's)"
    )
    parser.add_argument("--epochs", type=int, default=3, help="epochs the steps are split into")
    parser.add_argument("--seeds", type=_ints, help="classifier seeds, e.g. 42,43,44")
    parser.add_argument("--sizes", type=_ints, default=[64, 128], help="image_size rows")
    parser.add_argument(
        "--curriculum-epoch",
        type=int,
        default=1,
        help="epoch the losses table's extra losses start",
    )
    parser.add_argument(
        "--out", type=Path, help="work directories (default runs/ablations beside the project)"
    )
    parser.add_argument("--dataset", choices=list(PAPER), help="whose paper numbers to print")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE")
    args = parser.parse_args(argv)
    known = list(tables([64], 1))
    names = known if args.table == "all" else [t for t in args.table.split(",") if t]
    unknown = sorted(set(names) - set(known))
    if unknown or not names:
        parser.error(
            f"--table {args.table!r}: unknown {unknown or 'none given'}; choose from {known}"
        )
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps: must be >= 1, got {args.steps}")
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    project = args.project.resolve()
    out = (args.out or project.parent / "runs" / "ablations").resolve()
    results = ablations(
        project,
        names,
        out,
        parse_sets(args.set),
        steps=args.steps,
        epochs=args.epochs,
        seeds=args.seeds,
        sizes=args.sizes,
        curriculum_epoch=args.curriculum_epoch,
        dataset=args.dataset,
    )
    print_tables(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
