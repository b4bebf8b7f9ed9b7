"""The whole pipeline end to end, through the demo's code path, at a tiny size."""

from bkind.commands.demo import VARIANTS, run_demo
from bkind.project import Runner, load_project
from evaluation.metrics import headline

TINY_SYNTH = dict(agents=2, frames=90, videos=2, width=64, height=64, seed=3)
TINY_STAGES = {
    "discover": {
        "keypoints": 3,
        "image_size": 32,
        "frame_gap": 3,
        "epochs": 1,
        "steps_per_epoch": 4,
        "batch_size": 4,
        "curriculum_epoch": 1,
        "overlay_samples": 1,
    },
    "classify": {"seeds": [42, 43], "epochs": 1, "channels": [8, 8, 8], "window": 8},
    "evaluate": {"stills": 1},
}


def test_demo_runs_every_stage_and_compares_variants(tmp_path):
    report, results = run_demo(tmp_path, TINY_SYNTH, TINY_STAGES)
    assert report.is_file()
    html = report.read_text()
    for name in VARIANTS:
        assert name in html
    for name, metrics in results.items():
        assert 0.0 <= headline(metrics, "MAP_mean") <= 1.0
        assert headline(metrics, "pct_mse/mask_centroid") > 0
        has_kp = headline(metrics, "pct_mse/keypoints") is not None
        assert has_kp == (name != "ground-truth")
    # the ground-truth project never trained a keypoint model
    assert not (tmp_path / "runs" / "ground-truth" / "discover").exists()
    # a second run finds everything fresh
    for name in VARIANTS:
        runner = Runner(load_project(tmp_path / f"{name}.yaml"))
        assert runner.plan() == []
