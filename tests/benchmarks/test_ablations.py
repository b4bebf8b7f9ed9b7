"""``benchmarks/ablations.py`` end to end on a tiny synthetic project with a tiny budget."""

from __future__ import annotations

import importlib.util
import io
import json
import math
import sys

import pytest

from evaluation.synth import SynthConfig, make_dataset
from tests.benchmarks.test_runners import ROOT


def load_runner(name: str):
    """``benchmarks/<name>.py`` imported by path, registered so its dataclasses resolve."""
    spec = importlib.util.spec_from_file_location(
        f"bench_{name}", ROOT / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


TINY = [
    "discover.keypoints=3",
    "discover.image_size=32",
    "discover.batch_size=4",
    "discover.overlay_samples=1",
    "classify.epochs=1",
    "classify.window=4",
    "classify.channels=[8, 8]",
    "evaluate.stills=1",
]


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablations")
    cfg = SynthConfig(frames=40, width=96, height=96, frame_format="png", seed=3)
    return make_dataset(root / "synth", cfg)


def test_tables_run_from_shared_upstream_stages(project, tmp_path, capsys):
    ab = load_runner("ablations")
    args = [str(project), "--steps", "2", "--epochs", "2", "--seeds", "42,43", "--sizes", "32"]
    args += ["--table", "segmentation,target,inputs,image_size", "--out", str(tmp_path / "runs")]
    args += [a for s in TINY for a in ("--set", s)]
    assert ab.main(args) == 0
    rows = json.loads((tmp_path / "runs" / "ablations.json").read_text())
    by = {(r["table"], r["row"]): r for r in rows}
    assert list(by) == [
        ("segmentation", "tracked"),
        ("segmentation", "frame-by-frame"),
        ("target", "structural difference"),
        ("target", "image"),
        ("target", "image in bbox"),
        ("inputs", "pose"),
        ("inputs", "+conf"),
        ("inputs", "+cov"),
        ("image_size", "32 px"),
    ]
    for r in rows:
        assert r["steps"] == 2  # the budget, recorded per row
        assert math.isfinite(r["pct_mse"]) and math.isfinite(r["centroid"]), r
        assert math.isfinite(r["map_mean"]) and r["seeds"] == 2, r
    # the project's own settings run once: rows equal to them reuse the base run entirely
    base = by[("segmentation", "tracked")]
    assert base["ran"] == [
        "classify",
        "discover",
        "evaluate",
        "features",
        "heatmaps",
        "predict",
        "segment",
    ]
    assert base["seconds"] > 0 and base["shared_seconds"] == 0
    for key in [("target", "structural difference"), ("image_size", "32 px")]:
        assert by[key]["workdir"] == base["workdir"] and by[key]["ran"] == base["ran"]
        assert by[key]["pct_mse"] == base["pct_mse"]
    # discovery rows reuse the segment output; classifier-input rows the keypoints too
    assert "segment" in by[("segmentation", "frame-by-frame")]["ran"]
    for key in [("target", "image"), ("target", "image in bbox")]:
        assert "discover" in by[key]["ran"] and "segment" not in by[key]["ran"], by[key]
        assert by[key]["shared_seconds"] > 0  # the base run's segment time
        assert by[key]["centroid"] == base["centroid"]  # the same masks
    for key in [("inputs", "pose"), ("inputs", "+conf"), ("inputs", "+cov")]:
        assert set(by[key]["ran"]) == {"features", "classify", "predict", "evaluate"}, by[key]
        assert by[key]["pct_mse"] == base["pct_mse"]  # the same keypoints
    assert len({r["workdir"] for r in rows}) == 7
    out = capsys.readouterr().out
    assert "### inputs" in out and "| +cov |" in out and "| frame-by-frame |" in out
    # a second run finds every row fresh and reports the same rows, times included
    assert ab.main(args) == 0
    again = json.loads((tmp_path / "runs" / "ablations.json").read_text())
    assert again == rows


def test_loss_and_size_rows_vary_one_setting_each():
    ab = load_runner("ablations")
    t = ab.tables([64, 128, 256], curriculum_epoch=2)
    d = [r.changes["discover"] for r in t["losses"].rows]
    assert [(x["separation_weight"], x["equivariance_weight"]) for x in d] == [
        (0.0, 0.0),
        (0.05, 0.0),
        (0.0, 1.0),
        (0.05, 1.0),
    ]
    # the curriculum is set only where an extra loss is on, so "reconstruction only" is the
    # project's own run when the project has no extra losses
    assert "curriculum_epoch" not in d[0] and all(x["curriculum_epoch"] == 2 for x in d[1:])
    sizes = t["image_size"].rows
    assert [r.changes for r in sizes] == [{"discover": {"image_size": s}} for s in (64, 128, 256)]
    assert [r.paper for r in sizes] == [False, False, True]
    assert t["losses"].reuse == ("segment",) and t["inputs"].reuse[-1] == "heatmaps"


def test_print_tables_shows_the_papers_figure_only_for_its_full_method():
    ab = load_runner("ablations")
    both = dict(pct_mse=0.1, centroid=0.2, map_mean=0.5, map_std=0.01, seeds=3, seconds=12.0)
    rows = [
        ab.Result(
            "losses",
            "both",
            "",
            "w",
            600,
            **both,
            shared_seconds=5.0,
            ran=["discover"],
            paper_pct_mse=0.115,
            paper_map=0.768,
        ),
        ab.Result(
            "losses",
            "+ separation",
            "",
            "w2",
            600,
            pct_mse=0.0394,
            centroid=0.2,
            shared_seconds=17.0,
        ),
    ]
    buf = io.StringIO()
    ab.print_tables(rows, buf)
    text = buf.getvalue()
    assert (
        "| both | 0.1000 | 0.2000 | 0.500 +- 0.010 (3) | 12 + 5 | discover | 600 | 0.115 / 0.768 |"
        in text
    )
    assert "| + separation | 0.0394 | 0.2000 | - | 0 + 17 | none | 600 | - |" in text


def test_unknown_table_is_refused(project):
    ab = load_runner("ablations")
    with pytest.raises(SystemExit):
        ab.main([str(project), "--table", "segmentaton"])
