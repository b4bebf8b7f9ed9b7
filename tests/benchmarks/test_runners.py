"""The full-benchmark runners end to end on tiny datasets in the published layouts.

``benchmarks/calms21.py`` and ``benchmarks/flyvsfly.py`` import a release folder and run the
paper's protocol (:mod:`paper_protocol`): B-KinD and B-KinD-multi discovery, keypoint
regression onto the ground truth, classification from pose / +confidence / +covariance
features and from the ground-truth keypoints. Here the releases are a few short clips of two
bright ellipses whose ground-truth keypoints are points on those ellipses, so every stage has
something real to find; the settings are shrunk so both runners take seconds.
"""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from tests.pipeline.formats.conftest import (
    FLYTRACKER_NAMES,
    AgentClip,
    calms21_sequence,
    write_calms21_release,
    write_flytracker_movie,
)

ROOT = Path(__file__).resolve().parents[2]
N_FRAMES = 32
TINY = [
    "discover.keypoints=3",
    "discover.image_size=32",
    "discover.epochs=1",
    "discover.steps_per_epoch=2",
    "discover.batch_size=4",
    "discover.overlay_samples=1",
    "classify.seeds=[42, 43]",
    "classify.epochs=1",
    "classify.window=4",
    "classify.channels=[8, 8]",
    "evaluate.stills=1",
]
TINY_ARGS = [arg for s in TINY for arg in ("--set", s)]
VARIANTS = ("bkind", "bkind-multi")
MASKING = {"bkind": "none", "bkind-multi": "per_agent"}
FEATURES = ("pose", "+confidence", "+covariance")
STAGE_FILES = {
    "segment": ["{video}.masks.parquet", "{video}.tracks.parquet"],
    "discover": ["model.pt", "history.parquet", "config.json"],
    "heatmaps": ["{video}.parquet"],
    "features": ["{video}.parquet"],
    "classify": ["history.parquet", "models.pt"],
    "predict": ["{video}.parquet"],
    "evaluate": ["metrics.parquet", "report.html"],
}

MOUSE_POINTS = [(1, 0), (0.6, -0.6), (0.6, 0.6), (0.45, 0), (-0.5, -0.8), (-0.5, 0.8), (-1, 0)]
"""Body-frame offsets of CalMS21's nose, ears, neck, hips and tail base on the ellipse."""
FLY_POINTS = {
    "wing l": (-0.9, -0.7),
    "wing r": (-0.9, 0.7),
    **{
        f"leg {i}": (x, s * 1.1)
        for i, (x, s) in enumerate(
            [(0.5, -1), (0.5, 1), (0, -1), (0, 1), (-0.4, -1), (-0.4, 1)], start=1
        )
    },
}
"""Body-frame offsets of FlyTracker's wing and leg tips (the body point is the centre)."""


def load_runner(name: str):
    """The runner module ``benchmarks/<name>.py``, imported by path as a user runs it."""
    spec = importlib.util.spec_from_file_location(
        f"bench_{name}", ROOT / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def blocks(n_frames: int, classes: list, length: int = 5) -> list:
    """Per-frame labels cycling through ``classes`` in bouts of ``length`` frames."""
    return [classes[(f // length) % len(classes)] for f in range(n_frames)]


def parse_tables(text: str) -> list[list[list[str]]]:
    """The markdown tables of ``text``: a list of tables, each a list of rows of cells."""
    tables, current = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if current is None:
                current = []
                tables.append(current)
            if not all(re.fullmatch(r"-+", c) for c in cells):
                current.append(cells)
        else:
            current = None
    return tables


def check_tables(out: str, dataset_reference: str) -> tuple[dict, dict]:
    """Check the runner's two tables; return {method: %-MSE} and {(method, features): MAP}."""
    tables = parse_tables(out)
    assert len(tables) == 2, out
    (mse_header, *mse_rows), (map_header, *map_rows) = tables
    assert mse_header[:2] == ["method", "%-MSE (measured)"]
    mse = {r[0]: r[1] for r in mse_rows}
    assert set(mse) == {*VARIANTS, "mask centroid (baseline)"}, out
    for name, value in mse.items():
        assert math.isfinite(float(value)) and float(value) > 0, (name, value)
    # the paper's numbers are printed beside the measured ones (the baseline has none)
    assert all(float(r[2]) > 0 for r in mse_rows if r[0] in VARIANTS)

    assert map_header[:3] == ["method", "features", "MAP (measured, mean +- std over seeds)"]
    maps = {}
    for method, features, measured, paper in map_rows:
        mean, std = (float(x) for x in measured.split("+-"))
        assert 0.0 <= mean <= 1.0 and std >= 0.0, (method, features, measured)
        assert float(paper) > 0
        maps[(method, features)] = mean
    gt = f"ground-truth keypoints ({dataset_reference} reference)"
    assert set(maps) == {(v, f) for v in VARIANTS for f in FEATURES} | {(gt, "GT keypoints")}
    maps["gt"] = maps.pop((gt, "GT keypoints"))
    # Heading-aligned agent crops give B-KinD-multi keypoints that follow each body's
    # orientation even after two training steps; the centroids cannot (the GT points turn
    # with the body), nor can B-KinD's whole-frame keypoints after two steps.
    assert float(mse["bkind-multi"]) < float(mse["mask centroid (baseline)"]), out
    return mse, maps


def check_workdirs(
    project_dir: Path, video_ids: list[str], behaviours: list[str], mse: dict, maps: dict
) -> None:
    """The variant project files and work directories: settings, artifacts, the tables' values."""
    runs = project_dir / "runs"
    assert sorted(p.name for p in runs.iterdir()) == sorted(VARIANTS)
    for variant in VARIANTS:
        work = runs / variant
        for stage, names in STAGE_FILES.items():
            for name in names:
                for vid in video_ids if "{video}" in name else [None]:
                    path = work / stage / name.format(video=vid)
                    assert path.is_file(), path
        for features in ("pose", "conf", "cov", "gt"):
            path = project_dir / f"bench-{variant}-{features}.yaml"
            if features == "gt" and variant != VARIANTS[-1]:
                assert not path.exists()  # the ground truth runs once, on the last variant
                continue
            stages = yaml.safe_load(path.read_text())["stages"]
            assert stages["discover"]["masking"] == MASKING[variant]
            assert stages["discover"]["steps_per_epoch"] == 2  # --set reached every run
            assert stages["features"]["source"] == ("gt" if features == "gt" else "discovered")
            assert stages["features"].get("include_covariance", False) == (features == "cov")
        metrics = pd.read_parquet(work / "evaluate" / "metrics.parquet")
        head = metrics[metrics.behaviour.isna() & metrics.seed.isna() & (metrics.split == "test")]
        value = dict(zip(head.metric, head.value, strict=True))
        # The printed values are those of the metrics files. All feature sets of a variant
        # share its discovery, so the regression is the same in every run; the classifier's
        # last run here is the ground truth's (last variant) or +covariance.
        assert float(mse[variant]) == pytest.approx(value["pct_mse/keypoints"], abs=5e-4)
        assert float(mse["mask centroid (baseline)"]) == pytest.approx(
            value["pct_mse/mask_centroid"], abs=5e-4
        )
        last = "gt" if variant == VARIANTS[-1] else (variant, "+covariance")
        assert maps[last] == pytest.approx(value["MAP_mean"], abs=5e-4)
        # every behaviour has test positives, so each has a real AP (NaN when absent)
        ap = metrics[(metrics.metric == "AP_mean") & (metrics.split == "test")]
        ap = dict(zip(ap.behaviour, ap.value, strict=True))
        assert set(behaviours) <= set(ap)
        assert all(0.0 < ap[b] <= 1.0 for b in behaviours), ap
        # the discovered keypoints: K per agent for B-KinD-multi, K for the frame for B-KinD
        heat = pd.read_parquet(work / "heatmaps" / f"{video_ids[0]}.parquet")
        assert heat.keypoint.nunique() == 3
        assert heat.agent.nunique() == (2 if variant == "bkind-multi" else 1)


def test_calms21_runner(tmp_path, capsys):
    root = tmp_path / "calms21"
    clips = {
        "train": {"task1/train/mouse001_task1_annotator1": 0, "task1/train/mouse002_task1": 1},
        "test": {"task1/test/mouse003_task1_annotator1": 2},
    }
    made = {}
    splits = {}
    for split, names in clips.items():
        splits[split] = {}
        for name, seed in names.items():
            clip = made[name] = AgentClip(N_FRAMES, seed=seed)
            splits[split][name] = calms21_sequence(
                clip.points(MOUSE_POINTS),
                np.full((N_FRAMES, 2, 7), 0.9),
                blocks(N_FRAMES, [0, 1, 2, 3], 4 + seed),
            )
    write_calms21_release(root, splits, lambda path, split, name: made[name].write(path))

    out = tmp_path / "project"
    assert load_runner("calms21").main(["--root", str(root), "--out", str(out), *TINY_ARGS]) == 0
    mse, maps = check_tables(capsys.readouterr().out, "MARS")
    ids = ["mouse001_task1_annotator1", "mouse002_task1", "mouse003_task1_annotator1"]
    check_workdirs(out, ids, ["attack", "investigation", "mount"], mse, maps)


def test_flyvsfly_runner(tmp_path, capsys):
    root = tmp_path / "fvf"
    behs = ["lunge", "wing threat", "tussle"]
    movies = {
        ("train", "movieA"): (0, False),
        ("train", "movieB"): (1, True),
        ("test", "movieC"): (2, False),
    }
    for (split, movie), (seed, v73) in movies.items():
        clip = AgentClip(N_FRAMES, seed=seed)
        folder = root / split / movie
        data = np.zeros((2, N_FRAMES, len(FLYTRACKER_NAMES)))
        col = FLYTRACKER_NAMES.index
        data[:, :, col("pos x")] = clip.centers[..., 0].T
        data[:, :, col("pos y")] = clip.centers[..., 1].T
        data[:, :, col("ori")] = -clip.angles.T  # FlyTracker: counter-clockwise, y up
        data[:, :, col("major axis len")] = 2 * clip.axes[:, :1]
        data[:, :, col("minor axis len")] = 2 * clip.axes[:, 1:]
        pts = clip.points(list(FLY_POINTS.values()))
        for p, name in enumerate(FLY_POINTS):
            data[:, :, col(f"{name} x")] = pts[:, :, p, 0].T
            data[:, :, col(f"{name} y")] = pts[:, :, p, 1].T
        # bouts {fly, beh} of [start, end, flag] (1-based, inclusive): every behaviour in
        # every movie, the two flies' bouts overlapping (a multi-label frame)
        bouts = np.empty((2, 3), dtype=object)
        bouts[0, 0] = np.array([[3.0, 7.0, 0.0], [24.0, 27.0, 1.0]])
        bouts[1, 0] = np.zeros((0, 0))
        bouts[0, 1] = np.array([[17.0, 20.0, 0.0]])
        bouts[1, 1] = np.array([[6.0 + seed, 10.0 + seed, 0.0]])
        bouts[0, 2] = np.zeros((0, 0))
        bouts[1, 2] = np.array([[13.0, 15.0, 0.0], [29.0, 32.0, 0.0]])
        write_flytracker_movie(folder, movie, data, behs, bouts, v73=v73)
        clip.write(folder / f"{movie}.avi")

    out = tmp_path / "project"
    assert load_runner("flyvsfly").main(["--root", str(root), "--out", str(out), *TINY_ARGS]) == 0
    mse, maps = check_tables(capsys.readouterr().out, "FlyTracker")
    ids = ["test_movieC_movieC", "train_movieA_movieA", "train_movieB_movieB"]
    check_workdirs(out, ids, behs, mse, maps)
    # --no-classify on the same project reuses what was trained and runs no classification
    # feature sets beyond the pose run (whose evaluate still scores the labelled videos)
    args = ["--root", str(root), "--out", str(out), *TINY_ARGS, "--no-classify"]
    assert load_runner("flyvsfly").main(args) == 0
    text = capsys.readouterr().out
    assert "| bkind-multi | 0." in text and "| bkind-multi | pose |" in text
    assert "+confidence" not in text and "GT keypoints" not in text


@pytest.mark.parametrize("name", ["calms21", "flyvsfly"])
def test_runners_check_settings_before_importing(tmp_path, name):
    runner = load_runner(name)
    # the root does not exist: importing first would raise a FormatError, not these exits
    args = ["--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "project")]
    with pytest.raises(
        SystemExit, match=r"--variants 'bkind,bkind-mlti': unknown \['bkind-mlti'\]"
    ):
        runner.main([*args, "--variants", "bkind,bkind-mlti"])
    with pytest.raises(SystemExit, match="expected STAGE.KEY=VALUE"):
        runner.main([*args, "--set", "epochs=2"])
    with pytest.raises(SystemExit, match="unknown setting of discover 'epoch' .*'epochs'"):
        runner.main([*args, "--set", "discover.epoch=2"])
    with pytest.raises(SystemExit, match="unknown stage 'classifier' .*'classify'"):
        runner.main([*args, "--set", "classifier.epochs=2"])
