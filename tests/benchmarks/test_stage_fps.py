"""``benchmarks/stage_fps.py`` on a tiny synthetic world (no shared data): the tables' rows and
their arithmetic, and ``--frames`` cutting a one-video project as the fly projects are cut."""

from __future__ import annotations

import sys

import pytest

from tests.benchmarks.test_ablations import load_runner
from tests.benchmarks.test_runners import parse_tables

#: Tiny training budgets and model shapes: the wiring is under test, not the speed.
TINY = {
    "discover": {"steps": 1, "keypoints": 3, "image_size": 32, "batch_size": 4,
                 "overlay_samples": 1},
    "classify": {"seeds": [42], "epochs": 1, "window": 8, "channels": [8, 8]},
}  # fmt: skip


def test_synthetic_tables(tmp_path, capsys, monkeypatch):
    sf = load_runner("stage_fps")
    monkeypatch.setattr(sf, "TRAINING", TINY)
    out = tmp_path / "stage_fps.md"
    args = ["--no-flies", "--frames", "32", "--size", "64", "--workdir", str(tmp_path)]
    assert sf.main([*args, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.read_text() in text
    # parse_tables keeps right-aligned separator rows (``---:``): drop them
    inference, training = (
        [r for r in t if not all(set(c) <= set("-:") for c in r)] for t in parse_tables(text)
    )
    header, *body = inference
    assert header[:4] == ["video", "frames", "video fps", "stage"]
    stages = ["decode only", "segment", "heatmaps", "features", "predict"]
    assert [(r[0], r[3]) for r in body] == [(v, s) for v in ("synth00", "synth01") for s in stages]
    for _video, frames, fps, stage, note, seconds, rate, real, ratio in body:
        assert frames == "32" and fps == "30"
        rate = float(rate.split(" (")[0])
        assert float(seconds) >= 0 and rate > 0
        assert float(real) == pytest.approx(rate / 30, rel=0.02, abs=0.01)
        if stage == "decode only":
            assert ratio == "1.000"
        else:
            assert note.startswith("defaults") and float(ratio) > 0
    assert "`steps: 1`" in body[2][4]
    assert [r[:2] for r in training[1:]] == [
        ["synthetic mice 64px", "discover"],
        ["synthetic mice 64px", "classify"],
    ]
    assert all("(not default)" in r[2] for r in training[1:])


def test_frames_cuts_a_video(tmp_path):
    sf = load_runner("stage_fps")
    synth = sf.synth_project(tmp_path, 30, 64, {})
    video = synth.parent / "videos" / "synth00.mp4"
    path = sf.fly_project(tmp_path, video, 12, {})
    manifests, videos = sf.measure(path, "segment")
    assert videos["synth00"]["frames"] == 12 and videos["synth00"]["fps"] == 30
    assert [(m["stage"], m["video"]) for m in manifests] == [("segment", "synth00")]
    sys.modules.pop("bench_stage_fps", None)
