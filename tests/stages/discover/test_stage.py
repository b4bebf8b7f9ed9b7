"""The discover stage through the runner, with a test-only segment stage serving GT masks."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow.parquet as pq
import pytest
import torch
import yaml

from bkind.project import Runner, load_project
from pipeline.masks import MASKS_SCHEMA
from pipeline.stage import Artifact, Stage
from stages.discover import STAGE as DISCOVER
from stages.discover.inference import load_model
from tests.stages.discover.conftest import FRAME_MODE


@dataclass(frozen=True)
class GtSegmentConfig:
    pass


def copy_gt_masks(ctx) -> None:
    """Test-only segment stage: the synthetic world's ground-truth masks, same contract."""
    ctx.write_table("masks", pq.read_table(ctx.video.masks_gt), ctx.video.id)


GT_SEGMENT = Stage(
    name="segment",
    upstream=(),
    per_video=True,
    config=GtSegmentConfig,
    artifacts=(Artifact("masks", MASKS_SCHEMA),),
    run=f"{__name__}:copy_gt_masks",
)
STAGES = [GT_SEGMENT, DISCOVER]


@pytest.fixture(scope="module")
def synth_project(tmp_path_factory):
    from evaluation.synth import SynthConfig, make_dataset

    root = tmp_path_factory.mktemp("synth")
    path = make_dataset(
        root, SynthConfig(agents=2, frames=40, videos=2, width=64, height=64, seed=0)
    )
    raw = yaml.safe_load(path.read_text())
    raw["stages"] = {
        "discover": {
            "keypoints": 3,
            "image_size": 32,
            "width": 0.0625,
            "batch_size": 4,
            "epochs": 2,
            "steps_per_epoch": 3,
            "frame_gap": 3,
            "curriculum_epoch": 1,
            "overlay_samples": 2,
            **FRAME_MODE,
        }
    }
    path.write_text(yaml.safe_dump(raw))
    return path


def test_stage_trains_writes_artifacts_and_is_fresh_after(synth_project):
    project = load_project(synth_project, stages=STAGES)
    runner = Runner(project, STAGES)
    manifests = runner.run()
    assert [m["stage"] for m in manifests][-1] == "discover"
    out = project.workdir / "discover"
    man = json.loads((out / "manifest.json").read_text())
    paths = {r["path"] for r in man["outputs"]}
    assert {
        "discover/model.pt",
        "discover/history.parquet",
        "discover/config.json",
        "discover/loss.png",
    } <= paths
    assert "discover/overlays/epoch_002.png" in paths
    assert man["info"]["recon_loss"] == "mse" and man["info"]["steps"] == 6
    assert not (out / "checkpoints").exists() and not (out / "cache").exists()
    hist = pq.read_table(out / "history.parquet").to_pandas()
    assert list(hist["step"]) == [1, 2, 3, 4, 5, 6]
    # only the train video is covered
    assert all("synth01" not in k for k in man["inputs"])
    model, config = load_model(out / "model.pt")
    assert config["n_copies"] == 2 and config["masking"] == "per_agent"
    assert torch.load(out / "model.pt", weights_only=True)["format"].startswith(
        "bkind-discover-model"
    )
    assert runner.status(DISCOVER, None).state == "fresh"


def test_interrupted_stage_resumes_and_ends_like_an_uninterrupted_run(
    synth_project, monkeypatch, caplog
):
    import stages.discover.run as run_module
    from stages.discover.train import train

    project = load_project(synth_project, stages=STAGES)
    Runner(project, STAGES).run()  # fresh after the first test (or trains now)
    out = project.workdir / "discover"
    reference = torch.load(out / "model.pt", weights_only=True)["model"]

    class Killed(Exception):
        pass

    def stop_at_4(step, _):
        if step == 4:
            raise Killed

    monkeypatch.setattr(run_module, "train", lambda *a, **k: train(*a, **k, on_step=stop_at_4))
    with pytest.raises(Killed):
        Runner(project, STAGES).run(stage="discover")
    assert (out / "checkpoints" / "last.pt").is_file()
    runner = Runner(project, STAGES)
    assert runner.status(DISCOVER, None).state == "stale"  # the interrupted run's marker
    monkeypatch.setattr(run_module, "train", train)
    caplog.set_level("INFO", logger="stages.discover.train")
    runner.run()
    assert "resuming from" in caplog.text and "at step 3" in caplog.text
    hist = pq.read_table(out / "history.parquet").to_pandas()
    assert list(hist["step"]) == [1, 2, 3, 4, 5, 6]
    resumed = torch.load(out / "model.pt", weights_only=True)["model"]
    assert all(torch.equal(reference[k], resumed[k]) for k in reference)
    assert Runner(project, STAGES).status(DISCOVER, None).state == "fresh"


def test_force_trains_afresh_and_a_corrupt_checkpoint_is_a_one_line_error(
    synth_project, monkeypatch, caplog
):
    import stages.discover.run as run_module
    from pipeline.store import ArtifactError
    from stages.discover.train import train

    project = load_project(synth_project, stages=STAGES)
    Runner(project, STAGES).run()
    out = project.workdir / "discover"
    reference = torch.load(out / "model.pt", weights_only=True)["model"]

    class Killed(Exception):
        pass

    def stop_at_4(step, _):
        if step == 4:
            raise Killed

    monkeypatch.setattr(run_module, "train", lambda *a, **k: train(*a, **k, on_step=stop_at_4))
    with pytest.raises(Killed):
        Runner(project, STAGES).run(stage="discover")
    monkeypatch.setattr(run_module, "train", train)
    ckpt = out / "checkpoints" / "last.pt"
    caplog.set_level("INFO", logger="stages.discover.train")
    Runner(project, STAGES).run(stage="discover", force=True)
    assert "training afresh (--force)" in caplog.text and "at step" not in caplog.text
    hist = pq.read_table(out / "history.parquet").to_pandas()
    assert list(hist["step"]) == [1, 2, 3, 4, 5, 6]
    trained = torch.load(out / "model.pt", weights_only=True)["model"]
    assert all(torch.equal(reference[k], trained[k]) for k in reference)

    # a checkpoint left by a crash half-way through writing it (not atomic on every disk)
    monkeypatch.setattr(run_module, "train", lambda *a, **k: train(*a, **k, on_step=stop_at_4))
    with pytest.raises(Killed):
        Runner(project, STAGES).run(stage="discover")
    monkeypatch.setattr(run_module, "train", train)
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(ArtifactError) as err:
        Runner(project, STAGES).run()
    message = str(err.value)
    assert message.startswith(f"{ckpt}: not a readable checkpoint") and "--force" in message
    assert "\n" not in message
    Runner(project, STAGES).run(force=True)
    assert Runner(project, STAGES).status(DISCOVER, None).state == "fresh"


def test_a_minutes_stop_is_a_finished_run_and_a_longer_limit_continues_it(synth_project, caplog):
    raw = yaml.safe_load(synth_project.read_text())
    raw["workdir"] = "runs-minutes"
    raw["stages"]["discover"].update(steps=40, minutes=0.001)  # 60 ms of 40 steps
    path = synth_project.parent / "minutes.yaml"
    path.write_text(yaml.safe_dump(raw))
    project = load_project(path, stages=STAGES)
    Runner(project, STAGES).run()
    out = project.workdir / "discover"
    info = json.loads((out / "manifest.json").read_text())["info"]
    assert info["stopped_by"] == "minutes" and info["budget"] == {"steps": 40, "minutes": 0.001}
    assert info["total_steps"] == 40 and 1 <= info["steps"] < 40
    assert info["wall_seconds"] >= 0.06
    assert len(pq.read_table(out / "history.parquet")) == info["steps"]
    assert (out / "checkpoints" / "last.pt").is_file()  # kept for a longer limit
    runner = Runner(project, STAGES)
    assert runner.status(DISCOVER, None).state == "fresh" and runner.plan() == []

    raw["stages"]["discover"]["minutes"] = None
    path.write_text(yaml.safe_dump(raw))
    project = load_project(path, stages=STAGES)
    caplog.set_level("INFO", logger="stages.discover.train")
    Runner(project, STAGES).run()
    assert f"resuming from {out / 'checkpoints' / 'last.pt'} at step {info['steps']} of 40" in (
        caplog.text
    )
    info = json.loads((out / "manifest.json").read_text())["info"]
    assert info["stopped_by"] == "steps" and info["steps"] == 40
    hist = pq.read_table(out / "history.parquet").to_pandas()
    assert list(hist["step"]) == list(range(1, 41))
    assert not (out / "checkpoints").exists()
