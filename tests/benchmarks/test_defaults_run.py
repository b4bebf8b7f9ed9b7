"""``benchmarks/defaults_run.py`` on a tiny world: one run per variant from the segment
outputs it made once, the whole schedule read off the default run, and its tables."""

from __future__ import annotations

import json

from tests.benchmarks.test_ablations import load_runner
from tests.benchmarks.test_runners import parse_tables

TINY = {
    "discover": {"epochs": 2, "steps_per_epoch": 2, "keypoints": 3, "image_size": 32,
                 "batch_size": 4, "overlay_samples": 1},
    "classify": {"seeds": [42, 43], "steps": 2, "window": 8, "channels": [8, 8]},
}  # fmt: skip


def test_default_and_schedule_runs(tmp_path):
    dr = load_runner("defaults_run")
    out = tmp_path / "defaults_run.md"
    args = ["--frames", "40", "--size", "64x64", "--seeds", "0", "--workdir", str(tmp_path)]
    args += ["--set", json.dumps(TINY), "--out", str(out)]
    assert dr.main(args) == 0
    runs, means = parse_tables(out.read_text())
    header, *body = runs
    assert header[:3] == ["run", "discover steps", "discover"]
    assert [r[:2] for r in body] == [["default-s0", "4"], ["schedule-s0", "4"]]  # 2 x 2
    assert [r[:2] for r in means[1:]] == [["default", "1"], ["schedule", "1"]]
    i = header.index("%-MSE mask_centroid")
    assert body[0][i] == body[1][i]  # same masks in both runs
    # Each run started from the world's segment outputs, not its own segmentation.
    world = tmp_path / "world" / "work" / "segment" / "synth00.manifest.json"
    for name in ("default-s0", "schedule-s0"):
        run = tmp_path / name / "work" / "segment" / "synth00.manifest.json"
        assert json.loads(run.read_text())["started"] == json.loads(world.read_text())["started"]
    # A second call finds both runs done and runs nothing.
    records = (tmp_path / "results.jsonl").read_text()
    assert dr.main(args) == 0
    assert (tmp_path / "results.jsonl").read_text() == records
