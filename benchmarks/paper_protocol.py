"""The B-KinD-multi paper's protocol on an imported project, with the paper's numbers beside.

    python benchmarks/paper_protocol.py PROJECT.yaml [--dataset calms21|flyvsfly] [--set K=V ...]
                                       [--variants bkind,bkind-multi] [--no-classify]

Runs, from one imported project (``bkind import ...``):

* discovery twice: B-KinD (``discover.masking: none``) and B-KinD-multi (``per_agent``), each in
  its own work directory (``runs/bkind``, ``runs/bkind-multi`` next to the project);
* for each, the evaluate stage's keypoint regression (``pct_mse/keypoints``: the bias-free linear
  regression from discovered to ground-truth keypoints, fitted on train videos, scored on test
  videos, error in % of the image size);
* with labels, the 1D-conv classifier on features of the discovered keypoints: pose only,
  + confidence, + covariance (``MAP_mean`` / ``MAP_std`` over the classifier's seeds), and on the
  ground-truth keypoints (``features.source: gt``; the "supervised pose" reference, e.g. MARS
  keypoints on CalMS21).

Feature-set runs share the discovery of their variant (same work directory, only the
``features`` section changes), so discovery trains once per variant. The variant project files
are written next to the project (``bench-<variant>-<features>.yaml``) and kept, so any run can
be inspected or resumed with ``bkind run`` / ``bkind status``. ``--set`` overrides stage settings
for every run, e.g. ``--set discover.epochs=2 --set discover.backbone=resnet50``.

Prints the measured values next to the paper's (DESIGN.md, "Headline results"): a %-MSE table
(with the regression from the mask centroids alone as a baseline row, which the paper does not
report) and, with labels, a MAP table.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import yaml

from pipeline.project_file import write_project_file

log = logging.getLogger("paper_protocol")

PAPER = {
    "calms21": {
        "pct_mse": {"bkind": 1.681, "bkind-multi": 0.693},
        "MAP": {"bkind": 0.852, "bkind-multi": 0.864},
        "reference": ("MARS", 0.880),
    },
    "flyvsfly": {
        "pct_mse": {"bkind": 1.179, "bkind-multi": 0.115},
        "MAP": {"bkind": 0.727, "bkind-multi": 0.768},
        "reference": ("FlyTracker", 0.809),
    },
}
"""The paper's headline numbers (DESIGN.md)."""

MASKING = {"bkind": "none", "bkind-multi": "per_agent"}
FEATURE_SETS = {
    "pose": {"source": "discovered"},
    "conf": {"source": "discovered", "include_confidence": True},
    "cov": {"source": "discovered", "include_confidence": True, "include_covariance": True},
}
FEATURE_LABELS = {"pose": "pose", "conf": "+confidence", "cov": "+covariance", "gt": "GT keypoints"}


def parse_sets(items: list[str]) -> dict[str, dict]:
    """``["discover.epochs=2", ...]`` -> ``{"discover": {"epochs": 2}}`` (values parsed as YAML).

    Stage and setting names are checked here, so a typo exits before a long import; values
    are checked with the project when each run starts.
    """
    import dataclasses
    import difflib

    from stages import STAGES

    configs = {s.name: {f.name for f in dataclasses.fields(s.config)} for s in STAGES}
    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        stage, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise SystemExit(f"--set {item!r}: expected STAGE.KEY=VALUE")
        if stage not in configs:
            bad, kind, known = stage, "stage", set(configs)
        else:
            bad, kind, known = name, f"setting of {stage}", configs[stage]
        if bad not in known:
            hint = difflib.get_close_matches(bad, sorted(known), n=1)
            raise SystemExit(
                f"--set {item!r}: unknown {kind} {bad!r}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; choose from {', '.join(sorted(known))}"
            )
        out.setdefault(stage, {})[name] = yaml.safe_load(value)
    return out


def parse_variants(text: str) -> list[str]:
    """``"bkind,bkind-multi"`` -> the list of variants; an unknown name exits with a message."""
    variants = [v for v in text.split(",") if v]
    unknown = sorted(set(variants) - set(MASKING))
    if unknown or not variants:
        raise SystemExit(
            f"--variants {text!r}: unknown {unknown or 'none given'}; choose from {sorted(MASKING)}"
        )
    return variants


def variant_file(project: Path, variant: str, features: str, overrides: dict[str, dict]) -> Path:
    """Write the project file of one (variant, feature set) run next to ``project``."""
    doc = yaml.safe_load(project.read_text())
    stages = {k: dict(v or {}) for k, v in (doc.get("stages") or {}).items()}
    stages.setdefault("discover", {})["masking"] = MASKING[variant]
    stages["features"] = dict(
        stages.get("features", {}),
        **({"source": "gt"} if features == "gt" else FEATURE_SETS[features]),
    )
    for stage, values in overrides.items():
        stages.setdefault(stage, {}).update(values)
    doc["stages"] = stages
    doc["workdir"] = f"runs/{variant}"
    return write_project_file(
        project.with_name(f"bench-{variant}-{features}.yaml"),
        doc,
        [f"written by benchmarks/paper_protocol.py from {project.name}"],
    )


def run_and_read(path: Path) -> tuple[dict[str, float], float]:
    """Run every stale stage of the project at ``path``; return its headline metrics and seconds."""
    import pandas as pd

    from bkind.project import Runner, load_project

    project = load_project(path)
    t0 = time.perf_counter()
    Runner(project).run()
    seconds = time.perf_counter() - t0
    metrics = pd.read_parquet(project.workdir / "evaluate" / "metrics.parquet")
    head = metrics[
        metrics["behaviour"].isna() & metrics["seed"].isna() & (metrics["split"] == "test")
    ]
    return dict(zip(head["metric"], head["value"], strict=True)), seconds


def has_labels(project: Path) -> bool:
    doc = yaml.safe_load(project.read_text())
    return any(v.get("labels") for v in doc.get("videos", []) if v.get("split") == "test")


def protocol(
    project: Path,
    dataset: str | None,
    variants: list[str],
    overrides: dict[str, dict],
    classify: bool = True,
) -> list[dict]:
    """Run the protocol (module docstring); return one result row per run."""
    rows = []
    feature_sets = list(FEATURE_SETS) if classify and has_labels(project) else ["pose"]
    for variant in variants:
        for features in feature_sets:
            path = variant_file(project, variant, features, overrides)
            log.info("running %s", path.name)
            metrics, seconds = run_and_read(path)
            rows.append({"variant": variant, "features": features, "seconds": seconds, **metrics})
    if classify and has_labels(project):
        path = variant_file(project, variants[-1], "gt", overrides)
        metrics, seconds = run_and_read(path)
        rows.append({"variant": "gt", "features": "gt", "seconds": seconds, **metrics})
    return rows


def fmt(x: float | None, digits: int = 3) -> str:
    """``digits`` decimals; small values (a good %-MSE) to ``digits`` significant digits."""
    if x is None or x != x:
        return "-"
    if x != 0 and abs(x) < 10.0 ** (1 - digits):  # would print as 0.00x or 0.000
        return f"{x:.{digits}g}"
    return f"{x:.{digits}f}"


def print_tables(rows: list[dict], dataset: str | None, out=None) -> None:
    """Markdown tables of the measured values and the paper's (to ``out``, default stdout)."""
    # sys.stdout is looked up per call, not bound as the default at import time, so a
    # redirected stdout (contextlib.redirect_stdout, pytest's capture) receives the tables.
    out = out if out is not None else sys.stdout
    paper = PAPER.get(dataset or "", {})
    print("| method | %-MSE (measured) | %-MSE (paper) |", file=out)
    print("|---|---|---|", file=out)
    for r in rows:
        if r["features"] == "pose" and r["variant"] in MASKING:
            print(
                f"| {r['variant']} | {fmt(r.get('pct_mse/keypoints'))} | "
                f"{fmt(paper.get('pct_mse', {}).get(r['variant']))} |",
                file=out,
            )
    # The regression from the segment stage's mask centroids alone: what the discovered
    # keypoints must beat to carry pose (the paper reports no such number).
    centroid = next((r for r in rows if "pct_mse/mask_centroid" in r), None)
    if centroid is not None:
        print(
            f"| mask centroid (baseline) | {fmt(centroid['pct_mse/mask_centroid'])} | - |",
            file=out,
        )
    cls = [r for r in rows if "MAP_mean" in r]
    if cls:
        print(
            "\n| method | features | MAP (measured, mean +- std over seeds) | MAP (paper) |",
            file=out,
        )
        print("|---|---|---|---|", file=out)
        for r in cls:
            if r["variant"] == "gt":
                name, ref = paper.get("reference", ("supervised", None))
                label, p = f"ground-truth keypoints ({name} reference)", ref
            else:
                label, p = r["variant"], paper.get("MAP", {}).get(r["variant"])
            print(
                f"| {label} | {FEATURE_LABELS[r['features']]} | "
                f"{fmt(r['MAP_mean'])} +- {fmt(r.get('MAP_std'))} | {fmt(p)} |",
                file=out,
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("project", type=Path, help="an imported project.yaml")
    parser.add_argument("--dataset", choices=list(PAPER), help="whose paper numbers to print")
    parser.add_argument("--variants", default="bkind,bkind-multi", help="comma-separated")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE")
    parser.add_argument("--no-classify", action="store_true", help="only the keypoint regression")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    rows = protocol(
        args.project.resolve(),
        args.dataset,
        parse_variants(args.variants),
        parse_sets(args.set),
        not args.no_classify,
    )
    print_tables(rows, args.dataset)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
