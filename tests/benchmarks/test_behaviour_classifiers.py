"""``benchmarks/behaviour_classifiers.py`` end to end on a tiny synthetic world, both keypoint
sources, with a tiny discovery budget."""

from __future__ import annotations

import json
import sys

import pyarrow.parquet as pq

from tests.benchmarks.test_ablations import load_runner
from tests.benchmarks.test_runners import ROOT, parse_tables

ROW = "conv1d (demo CPU settings)"


def test_gt_and_discovered_rows(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # for `from machine import ...`
    bc = load_runner("behaviour_classifiers")
    monkeypatch.setattr(bc, "SEEDS", [42])  # one classifier seed: the wiring is under test
    args = ["--worlds", "0", "--frames", "120", "--size", "96", "--steps", "2"]
    args += ["--source", "gt", "discovered", "masks", "--rows", ROW, "--workdir", str(tmp_path)]
    assert bc.main(args) == 0
    records = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [(r["source"], r["row"]) for r in records] == [
        ("gt", ROW),
        ("discovered", ROW),
        ("masks", ROW),
    ]
    gt, disc, masks = records
    # Each source is a project of its own: gt trains no keypoint model, discovered does.
    assert gt["settings"] == {**bc.DISCOVER, "steps": 2, "steps_per_epoch": 2}
    assert gt["discover"] == gt["heatmaps"] == 0.0
    assert disc["discover"] > 0 and disc["heatmaps"] > 0
    assert (tmp_path / "world0" / "work-discovered" / "discover" / "model.pt").is_file()
    assert not (tmp_path / "world0" / "work-gt" / "discover").exists()
    # The masks baseline segments but discovers nothing, and its features have no keypoint.
    assert masks["segment"] > 0 and masks["discover"] == masks["heatmaps"] == 0.0
    columns = pq.read_schema(
        tmp_path / "world0" / "work-masks" / "features" / "synth00.parquet"
    ).names
    assert any(c.startswith("mask_") for c in columns)
    assert not any("_kp" in c for c in columns), columns
    for r in records:
        assert 0 <= r["MAP"] <= 1 and r["classify+"] > 0
    out = capsys.readouterr().out
    main, stages = ([r[:2] for r in t if r[0] in bc.SOURCES] for t in parse_tables(out)[:2])
    assert main == [["gt", ROW], ["discovered", ROW], ["masks", ROW]]
    assert stages == [["discovered", "0"], ["gt", "0"], ["masks", "0"]]
    assert "MAP(discovered) / MAP(gt)" in out
    assert "| MAP discovered | MAP masks only |" in out
    # A second run finds the rows finished and re-runs nothing; --table only prints.
    assert bc.main(args) == 0
    assert "finished before" in capsys.readouterr().out
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 3
    assert bc.main([*args, "--table"]) == 0
    assert "| gt | " + ROW in capsys.readouterr().out
    sys.modules.pop("bench_behaviour_classifiers", None)
