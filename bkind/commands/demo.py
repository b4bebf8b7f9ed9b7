"""Run the whole pipeline on an embedded synthetic dataset, on the CPU, and write the report.

The demo makes a small synthetic video set of two identical mice with exact ground truth
(``bkind synth``), then runs four projects on it that differ in one thing only:

* ``bkind-multi``: keypoints discovered with per-agent masking (the method of this tool);
* ``bkind``: the single-agent B-KinD baseline (``masking: none``);
* ``ground-truth``: the classifier on the ground-truth keypoints (an upper bound);
* ``bkind-multi-conv1d``: the first project's keypoints with the CalMS21 1D-conv baseline
  classifier instead of the boosted trees, the papers' protocol, side by side.

The first three use gradient-boosted trees on windowed features (``classifier: gbm``), which
learn the rare behaviours of a small project where the 1D-conv baseline does not.

It prints the headline figures (MAP of the behaviour classifier, %-MSE of the keypoint
regression, and the mask-centroid baseline) and writes ``report.html`` with the four side
by side. Re-running it reuses every fresh stage.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: The synthetic dataset of the demo: three videos (two train, one test) of two identical mice.
DEMO_SYNTH = dict(
    agents=2, frames=900, videos=3, width=192, height=192, appearance="same", body="mouse", seed=7
)

#: CPU-sized stage settings shared by the demo's projects (see the README for the full ones).
DEMO_STAGES: dict[str, dict[str, Any]] = {
    "segment": {"method": "background"},
    # The discovery defaults (heading-aligned agent crops at 64 px), at a CPU budget: 300
    # steps in 5 epochs of 60, on every device (steps: auto would train 5 x 60 as well).
    "discover": {
        "keypoints": 8,
        "frame_gap": 4,
        "steps": 300,
        "steps_per_epoch": 60,
        "curriculum_epoch": 2,
        "overlay_samples": 4,
    },
    "features": {},
    # Boosted trees (the 1D-conv settings are for the conv1d variant).
    "classify": {"classifier": "gbm", "seeds": [42, 43, 44], "epochs": 8, "channels": [32, 32, 32]},
    "evaluate": {},
}

#: The projects of the demo: name -> changes to DEMO_STAGES. B-KinD sees whole frames
#: (``input: auto`` resolves to frames without masking), at the same number of steps.
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "bkind-multi": {"discover": {"masking": "per_agent"}},
    "bkind": {"discover": {"masking": "none", "image_size": 96, "batch_size": 8}},
    "ground-truth": {"features": {"source": "gt"}, "evaluate": {"keypoints": False}},
    "bkind-multi-conv1d": {
        "discover": {"masking": "per_agent"},
        "classify": {"classifier": "conv1d"},
    },
}

QUICK_SYNTH = dict(frames=300, width=128, height=128)
QUICK_STAGES = {
    "discover": {"steps": 40, "steps_per_epoch": 20, "curriculum_epoch": 1},
    "classify": {
        "seeds": [42],
        "epochs": 2,
        "channels": [16, 16, 16],
        "window": 30,
        "gbm_iterations": 30,
    },
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--workdir",
        default="bkind-demo",
        help="folder for the data, runs and report (default ./bkind-demo)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a much smaller run (about a minute) to check the installation",
    )


def _merge(base: dict[str, dict[str, Any]], *changes: dict[str, dict[str, Any]]) -> dict:
    out = {k: dict(v) for k, v in base.items()}
    for change in changes:
        for stage, params in change.items():
            out.setdefault(stage, {}).update(params)
    return out


def write_variant(data_yaml: Path, out: Path, name: str, stages: dict[str, dict[str, Any]]) -> Path:
    """Write the project file of one demo variant, pointing at the synthetic data."""
    import yaml

    from pipeline.project_file import write_project_file

    project = yaml.safe_load(data_yaml.read_text())
    base = data_yaml.parent
    for v in project["videos"]:
        for key in ("path", "labels", "keypoints_gt", "masks_gt"):
            if v.get(key):
                v[key] = str((base / v[key]).resolve())
    project["workdir"] = str((out / "runs" / name).resolve())
    project["device"] = "cpu"
    project["stages"] = stages
    return write_project_file(out / f"{name}.yaml", project)


def run_demo(
    out: Path,
    synth: dict[str, Any],
    stages: dict[str, dict[str, Any]],
    variants: dict[str, dict[str, dict[str, Any]]] = VARIANTS,
) -> tuple[Path, dict[str, Any]]:
    """Make the synthetic data, run each variant project and write the comparison report.

    Returns
    -------
    The report's path and, per variant, its ``metrics.parquet`` as a DataFrame.
    """
    from bkind.project import Runner, load_project
    from evaluation.report import ReportData, write_report
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.store import read_table
    from stages.evaluate import mask_quality

    t0 = time.perf_counter()
    out = Path(out).resolve()
    log.info("demo: writing the synthetic dataset to %s", out / "data")
    data_yaml = make_dataset(out / "data", SynthConfig(**synth))
    results, masks = {}, None
    for name, change in variants.items():
        path = write_variant(data_yaml, out, name, _merge(stages, change))
        log.info("demo: running the %s project (%s)", name, path.name)
        project = load_project(path)
        Runner(project).run()
        results[name] = read_table(project.workdir / "evaluate" / "metrics.parquet").to_pandas()
        if masks is None:
            # Every variant segments alike: the first one's masks stand for all.
            masks = mask_quality(project.workdir, list(project.videos))
    seconds = time.perf_counter() - t0
    report = out / "report.html"
    first = next(iter(results))
    write_report(
        report,
        ReportData(
            title="bkind-multi demo: two identical synthetic mice",
            metrics=results[first],
            comparison=results,
            masks=masks or (),
            notes=[
                f"Synthetic data: {synth}; stage settings: {stages}",
                f"Wall time of this run: {seconds:.0f} s (cached stages are not re-run).",
                "Each project's own report (PR curves, ethograms, keypoint stills, loss "
                "curves): runs/<project>/evaluate/report.html",
            ],
        ),
    )
    return report, results


def run(args: argparse.Namespace) -> int:
    from evaluation.metrics import headline

    t0 = time.perf_counter()
    synth = dict(DEMO_SYNTH, **(QUICK_SYNTH if args.quick else {}))
    stages = _merge(DEMO_STAGES, QUICK_STAGES if args.quick else {})
    report, results = run_demo(Path(args.workdir), synth, stages)
    seconds = time.perf_counter() - t0
    print(f"\nbkind demo finished in {seconds:.0f} s. Report: {report}\n")
    print(f"{'project':<14} {'MAP (mean+-std)':>16} {'%-MSE keypoints':>16} {'%-MSE centroid':>15}")
    for name, m in results.items():
        mp, sd = headline(m, "MAP_mean"), headline(m, "MAP_std")
        kp, cen = headline(m, "pct_mse/keypoints"), headline(m, "pct_mse/mask_centroid")
        map_text = "-" if mp is None else f"{mp:.3f}+-{sd or 0:.3f}"
        print(
            f"{name:<14} {map_text:>16} {'-' if kp is None else f'{kp:.3f}':>16} "
            f"{'-' if cen is None else f'{cen:.3f}':>15}"
        )
    return 0
