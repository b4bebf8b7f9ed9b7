"""``benchmarks/predict_memory.py`` on tiny videos: its table, paired with this checkout itself."""

from __future__ import annotations

import pyarrow.parquet as pq

from tests.benchmarks.test_ablations import ROOT, load_runner
from tests.benchmarks.test_runners import parse_tables


def test_paired_table_on_tiny_videos(tmp_path):
    pm = load_runner("predict_memory")
    out = tmp_path / "predict_memory.md"
    args = ["--frames", "90", "--features", "4", "--classifier", "gbm", "--row-group", "16"]
    args += ["--pair-with", str(ROOT), "--workdir", str(tmp_path), "--out", str(out)]
    assert pm.main(args) == 0
    (table,) = parse_tables(out.read_text())
    header, *body = table
    assert header[:3] == ["classifier", "frames", "this: peak MB"] and header[-1] == "identical"
    assert [(r[0], r[1], r[3], r[-1]) for r in body] == [("gbm", "90", "1.00", "True")]
    assert float(body[0][2]) > 0 and float(body[0][4]) >= 0
    features = tmp_path / "this" / "gbm" / "work" / "features" / "v2.parquet"
    assert pq.ParquetFile(features).num_row_groups == 6  # 90 frames in groups of 16
