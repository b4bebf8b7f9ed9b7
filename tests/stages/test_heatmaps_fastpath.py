"""The heatmaps stage's fast path: prefetching decode thread, precision, compile; same table."""

from __future__ import annotations

import dataclasses
import threading

import pandas as pd
import pytest
import torch

from pipeline.store import ArtifactError
from stages.heatmaps import HeatmapsConfig
from stages.heatmaps.run import autocast_dtype, paired_batches, prefetched
from tests.stages.discover.conftest import TINY_STAGE
from tests.stages.test_heatmaps import _frames_dir, _masks


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _decode_threads() -> int:
    return sum(t.name == "heatmaps-decode" for t in threading.enumerate())


def test_prefetched_keeps_order_and_raises_where_the_producer_failed():
    def produce():
        yield from range(5)
        raise KeyError("frame 5 is broken")

    got = []
    with pytest.raises(KeyError, match="frame 5 is broken"):
        for x in prefetched(produce(), depth=2):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]
    assert list(prefetched(iter(range(7)), depth=3)) == list(range(7))
    assert list(prefetched(iter(range(7)), depth=0)) == list(range(7))
    assert _decode_threads() == 0


def test_prefetched_stops_its_thread_when_the_consumer_stops_early():
    produced = []

    def produce():
        for i in range(1000):
            produced.append(i)
            yield i

    for x in prefetched(produce(), depth=2):
        if x == 3:
            break
    assert _decode_threads() == 0
    assert len(produced) <= 3 + 1 + 2 + 1  # consumed, in flight, queued, one blocked put


def test_a_frame_count_mismatch_reaches_the_stage_through_the_thread(tmp_path):
    frames = _frames_dir(tmp_path, 7)
    masks = _masks(tmp_path / "m.parquet", 5)
    with pytest.raises(ArtifactError, match=r"m\.parquet: ends after 5 frames"):
        list(prefetched(paired_batches(frames, masks, 2), depth=2))
    assert _decode_threads() == 0


def test_precision_resolution_on_a_cpu():
    assert autocast_dtype("auto", "cpu") is None and autocast_dtype("bf16", "cpu") is None
    assert autocast_dtype("fp32", "cuda") is None
    with pytest.raises(ValueError, match="prefetch: must be >= 0"):
        HeatmapsConfig(prefetch=-1).validate()


# ---------------------------------------------------------------- the stage, both paths


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny synthetic project with segment and discover run."""
    import yaml

    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset

    root = tmp_path_factory.mktemp("hmfast")
    path = make_dataset(root, SynthConfig(frames=22, videos=2, width=80, height=64, seed=7))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["stages"] = {"discover": dict(TINY_STAGE)}
    path.write_text(yaml.safe_dump(data))
    project = load_project(path)
    Runner(project).run(until="discover")
    return project


def _heatmaps(project, **config) -> tuple[pd.DataFrame, dict]:
    """Run the heatmaps stage function for the first video with ``config``; its table and info."""
    from pipeline.stage import StageContext
    from stages import STAGES
    from stages.heatmaps.run import run

    by_name = {st.name: st for st in STAGES}
    video = project.videos[0]
    cfg = HeatmapsConfig(**config)
    ctx = StageContext(project, by_name["heatmaps"], cfg, by_name, video, [video])
    run(ctx)
    return pd.read_parquet(ctx.path("")), ctx.info


def test_prefetching_gives_exactly_the_plain_table(trained):
    plain, info0 = _heatmaps(trained, batch_size=4, prefetch=0)
    fast, info2 = _heatmaps(trained, batch_size=4, prefetch=3)
    assert len(plain) == 22 * 2 * 3  # frames x agents x keypoints; 6 batches, the last short
    pd.testing.assert_frame_equal(fast, plain, check_exact=True)
    for info in (info0, info2):
        assert info["frames"] == 22 and info["frames_per_second"] > 0
        assert info["precision"] == "fp32" and info["input_wait_seconds"] >= 0
    assert info2["prefetch"] == 3 and not info2["channels_last"]  # a CPU: contiguous layout
    assert _decode_threads() == 0


def test_compiled_model_gives_the_same_table(trained, monkeypatch):
    # The eager backend traces the model with TorchDynamo, as torch.compile does, without
    # the minutes a C++ compile of the generated kernels would take on a CPU.
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend="eager", **kw))
    plain, _ = _heatmaps(trained, batch_size=8)
    compiled, info = _heatmaps(trained, batch_size=8, compile=True)
    assert info["compiled"]
    pd.testing.assert_frame_equal(compiled, plain, check_exact=True)


def test_config_fields_are_validated_from_the_project_file():
    from pipeline.config import config_from_dict

    cfg = config_from_dict(HeatmapsConfig, {"precision": "bf16", "compile": True}, "p.yaml")
    assert dataclasses.asdict(cfg)["precision"] == "bf16" and cfg.compile
    with pytest.raises(ValueError, match="precision"):
        config_from_dict(HeatmapsConfig, {"precision": "fp16"}, "p.yaml")
