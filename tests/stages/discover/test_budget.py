"""The training budget: ``steps`` (auto by device, or a number), ``minutes``, resume, progress."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import torch

import pipeline.progress
import stages.discover
import stages.discover.train as trainer
from pipeline.config import ProjectError, config_from_dict
from stages.discover import DiscoverConfig
from stages.discover.checkpoint import load_checkpoint, resume_key
from stages.discover.data import VideoSource, build_training_data
from stages.discover.train import train
from tests.stages.discover.conftest import Interrupted, interrupt_at, tiny_config


def _data(ellipse_video, cfg):
    video, masks = ellipse_video
    data = build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)
    data.fingerprint = "ellipses"
    return data


def test_auto_steps_are_the_epoch_schedule_on_cuda_and_at_most_600_on_a_cpu():
    default = DiscoverConfig()  # 15 epochs
    assert default.total_steps(280, "cuda") == 15 * 280  # the paper's schedule
    assert default.total_steps(280, "cpu") == 600  # BENCHMARKS' real-flies CPU recipe
    assert default.total_steps(20, "cpu") == 300  # a shorter schedule is kept
    short = DiscoverConfig(epochs=2, steps_per_epoch=5)
    assert short.total_steps(5, "cpu") == short.total_steps(5, "cuda") == 10
    demo = DiscoverConfig(steps=300, steps_per_epoch=60)  # the demo's 5 x 60
    assert demo.total_steps(60, "cpu") == demo.total_steps(60, "cuda") == 300
    assert DiscoverConfig(steps=2000).total_steps(7, "cpu") == 2000  # a number is exact


def test_budget_settings_are_checked():
    where = "p.yaml: stages.discover"
    assert config_from_dict(DiscoverConfig, {"steps": 40}, where).steps == 40
    assert config_from_dict(DiscoverConfig, {"minutes": 5}, where).minutes == 5.0
    for data, msg in [
        ({"steps": "all"}, "stages.discover.steps: expected int or 'auto', got 'all'"),
        ({"steps": 0}, "steps: must be >= 1, got 0"),
        ({"minutes": 0}, "minutes: must be positive, got 0.0"),
    ]:
        with pytest.raises(ProjectError, match=msg):
            config_from_dict(DiscoverConfig, data, where)


def test_resume_key_holds_the_resolved_total_where_the_schedule_needs_it():
    cosine = DiscoverConfig(schedule="cosine")
    assert resume_key(cosine, "d", 600) != resume_key(cosine, "d", 4200)  # cpu vs cuda auto
    assert resume_key(cosine, "d", 600) == resume_key(
        DiscoverConfig(schedule="cosine", steps=600, epochs=3, minutes=2.0), "d", 600
    )
    constant = DiscoverConfig()  # the steps do not depend on the total: a longer run continues
    assert resume_key(constant, "d", 600) == resume_key(constant, "d", 4200)


def test_a_number_of_steps_runs_exactly_that_many_with_a_short_last_epoch(ellipse_video, tmp_path):
    cfg = tiny_config(steps=7, epochs=1, steps_per_epoch=3)  # epochs is not used
    result = train(_data(ellipse_video, cfg), cfg, tmp_path)
    assert list(result.history["step"]) == list(range(1, 8))
    assert list(result.history["epoch"]) == [0, 0, 0, 1, 1, 1, 2]
    info = result.info
    assert info["budget"] == {"steps": 7, "minutes": None}
    assert (info["total_steps"], info["steps"], info["epochs"]) == (7, 7, 3)
    assert info["stopped_by"] == "steps" and info["wall_seconds"] >= info["train_seconds"] > 0
    assert (tmp_path / "overlays" / "epoch_003.png").is_file()  # the short epoch has its own


def test_auto_steps_on_a_cpu_are_capped(ellipse_video, tmp_path, monkeypatch):
    monkeypatch.setattr(stages.discover, "CPU_STEPS", 5)
    cfg = tiny_config(epochs=3, steps_per_epoch=4)
    result = train(_data(ellipse_video, cfg), cfg, tmp_path, device="cpu", plots=False)
    assert len(result.history) == 5
    assert result.info["total_steps"] == 5 and result.info["budget"]["steps"] == "auto"


def test_a_minutes_limit_stops_early_and_a_longer_one_continues(ellipse_video, tmp_path):
    full_cfg = tiny_config(steps=20, steps_per_epoch=6)
    data = _data(ellipse_video, full_cfg)
    full = train(data, full_cfg, tmp_path / "full", plots=False)

    cfg = tiny_config(steps=20, steps_per_epoch=6, minutes=0.001)  # 60 ms
    stopped = train(data, cfg, tmp_path / "b", plots=False)
    n = len(stopped.history)
    assert 1 <= n < 20 and stopped.info["steps"] == n
    assert stopped.info["stopped_by"] == "minutes" and stopped.info["total_steps"] == 20
    assert stopped.info["wall_seconds"] >= 0.06
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == n

    # Still out of time on a re-run with the same limit: no further step.
    again = train(data, cfg, tmp_path / "b", plots=False)
    assert len(again.history) == n and again.info["stopped_by"] == "minutes"

    resumed = train(data, full_cfg, tmp_path / "b", plots=False)  # no limit: continues
    assert list(resumed.history["step"]) == list(range(1, 21))
    assert resumed.info["stopped_by"] == "steps"
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_with_a_step_budget_ends_where_an_uninterrupted_run_ends(ellipse_video, tmp_path):
    cfg = tiny_config(
        steps=10,
        steps_per_epoch=4,
        schedule="cosine",  # the learning rate depends on the resolved total
        checkpoint_every=3,
        dropout=0.2,
        augment_flip=True,
        augment_rotate=20.0,
        curriculum_epoch=1,
    )
    data = _data(ellipse_video, cfg)
    full = train(data, cfg, tmp_path / "a", plots=False)

    with pytest.raises(Interrupted):
        train(data, cfg, tmp_path / "b", on_step=interrupt_at(7), plots=False)
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == 6
    resumed = train(data, cfg, tmp_path / "b", plots=False)
    assert list(resumed.history["step"]) == list(range(1, 11))
    for column in ("loss", "lr"):
        assert np.array_equal(full.history[column].to_numpy(), resumed.history[column].to_numpy())
    assert full.history["lr"].iloc[-1] < 0.1 * cfg.lr  # decayed over the 10 steps
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_one_progress_bar_counts_the_steps_of_the_whole_run(ellipse_video, tmp_path, monkeypatch):
    bars = []

    def recording(iterable, **kwargs):
        bars.append(kwargs)
        yield from iterable

    monkeypatch.setattr(trainer, "progress", recording)
    cfg = tiny_config(steps=6, steps_per_epoch=2, checkpoint_every=1)
    data = _data(ellipse_video, cfg)

    with pytest.raises(KeyboardInterrupt):
        train(data, cfg, tmp_path, on_step=interrupt_at(4, KeyboardInterrupt), plots=False)
    train(data, cfg, tmp_path, plots=False)
    assert [(b["total"], b["initial"]) for b in bars] == [(6, 0), (6, 4)]


def test_the_progress_bar_shows_an_eta_after_a_resume(monkeypatch):
    monkeypatch.setattr(pipeline.progress, "enabled", lambda: True)
    out = io.StringIO()
    for _ in pipeline.progress.progress(
        range(6), desc="discover", total=10, initial=4, unit="step", mininterval=0, file=out
    ):
        time.sleep(0.02)
    text = out.getvalue()
    assert "9/10 [" in text and "<00:0" in text and "step/s" in text  # steps, ETA, rate


def test_steps_equal_to_an_epoch_schedule_train_the_same_model(ellipse_video, tmp_path):
    # what keeps the demo's figures: 5 epochs x 60 steps became steps: 300 (here 2 x 3)
    by_epochs = tiny_config(epochs=2, steps_per_epoch=3, dropout=0.2, curriculum_epoch=1)
    by_steps = tiny_config(steps=6, steps_per_epoch=3, dropout=0.2, curriculum_epoch=1)
    data = _data(ellipse_video, by_epochs)
    a = train(data, by_epochs, tmp_path / "a", plots=False)
    b = train(data, by_steps, tmp_path / "b", plots=False)
    cols = ["step", "epoch", "loss", "separation", "lr"]
    assert a.history[cols].equals(b.history[cols])
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
