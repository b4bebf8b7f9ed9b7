"""DistributedDataParallel training on CPU: 2 gloo processes against 1 process, resume, rank 0 writes.

The processes are started the way torchrun starts them (RANK, LOCAL_RANK, WORLD_SIZE,
MASTER_ADDR=127.0.0.1 and a free MASTER_PORT in the environment), on the loopback interface.

Agreement: a 2-process run and a 1-process run with the same global batch and seed see the
same pairs, the same augmentations, the same (synchronised) BatchNorm statistics and the same
means over present agents; what differs is floating-point summation order, which Adam's
normalised first steps amplify. Measured (lr 2e-3): on the synthetic mice at 64 px, losses
agree to 1e-6 relative over the first 3 steps and 3.2e-4 after 6 (the small equivariance term
to 2.7e-5 absolute, 1% of itself), parameters to 1.7e-3
(less than one Adam step); on the ellipses at 32 px, interrupted and resumed, losses to
1.4e-5 and parameters to 1.6e-4 after 8 steps. Without synchronised BatchNorm the losses
differ by 1e-2 from the first step.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from stages.discover import DiscoverConfig
from stages.discover.data import EpochSampler, VideoSource, build_training_data, epoch_order
from stages.discover.train import (
    GlobalBatchNorm2d,
    RankSampler,
    load_checkpoint,
    local_batch_size,
    sync_batchnorm,
    train,
)
from tests.stages.discover.conftest import FRAME_MODE, tiny_config

REPO = Path(__file__).resolve().parents[3]
# lr is 2e-3 in both runs below; tolerances at about 5x the measured differences (module doc).
CLI_LOSS_RTOL, CLI_PARAM_ATOL = 2e-3, 5e-3
LOSS_RTOL, PARAM_ATOL = 1e-4, 1e-3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rank_env(rank: int, world: int, port: int) -> dict[str, str]:
    """The environment torchrun gives rank ``rank`` of ``world`` on one machine."""
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "LOCAL_RANK", "WORLD_SIZE")}
    env.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_WORLD_SIZE=str(world),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO),
    )
    return env


def launch(args: list[str], world: int = 2, timeout: float = 120) -> list[str]:
    """Run ``python args...`` as ``world`` ranks; return each rank's stderr. Fails on any error."""
    port = free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, *args],
            env=rank_env(r, world, port),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in range(world)
    ]
    logs = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=timeout)
            logs.append(err)
    finally:
        for p in procs:  # a rank that failed leaves the others waiting in a collective
            if p.poll() is None:
                p.kill()
                p.wait()
    codes = [p.returncode for p in procs]
    assert codes == [0] * world, f"exit codes {codes}:\n" + "\n---\n".join(logs)
    return logs


def max_difference(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """Largest absolute difference between the floating-point tensors of two state dicts."""
    assert a.keys() == b.keys()
    return max(
        float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point()
    )


# ------------------------------------------------------------------------- no processes needed


def test_the_global_batch_must_split_over_the_processes():
    assert local_batch_size(8, 2) == 4 and local_batch_size(5, 1) == 5
    with pytest.raises(ValueError, match=r"batch_size: 5 does not split over WORLD_SIZE=2"):
        local_batch_size(5, 2)


def test_rank_shares_make_up_the_single_process_batches():
    order = epoch_order(7, 12, seed=3, epoch=1)
    single = list(EpochSampler(order, 1, 4))  # resumed at step 1 of batches of 4
    shares = [RankSampler(order, 1, 1, 4, rank, 2) for rank in range(2)]
    assert [len(s) for s in shares] == [4, 4]
    a, b = (list(s) for s in shares)
    merged = [
        key for step in range(2) for key in a[2 * step : 2 * step + 2] + b[2 * step : 2 * step + 2]
    ]
    assert merged == single


def test_global_batchnorm_is_batchnorm_in_one_process(tmp_path):
    import torch.distributed as dist

    torch.manual_seed(0)
    plain = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    synced = sync_batchnorm(torch.nn.Sequential(*(m for m in _copy(plain))), "cpu")
    assert isinstance(synced[1], GlobalBatchNorm2d)
    x = torch.randn(5, 3, 9, 9) * 3 + 2
    w = torch.randn(5, 4, 7, 7)  # a loss whose gradient is not rounding noise
    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1
    )
    try:
        for _ in range(2):  # training mode: batch statistics, running statistics updated
            ya, yb = plain(x), synced(x)
            (ya * w).sum().backward()
            (yb * w).sum().backward()
    finally:
        dist.destroy_process_group()
    torch.testing.assert_close(yb, ya, rtol=1e-5, atol=1e-5)
    for pa, pb in zip(plain.parameters(), synced.parameters(), strict=True):
        torch.testing.assert_close(pb.grad, pa.grad, rtol=1e-4, atol=1e-5)
    bn_a, bn_b = plain[1], synced[1]
    torch.testing.assert_close(bn_b.running_mean, bn_a.running_mean)
    torch.testing.assert_close(bn_b.running_var, bn_a.running_var)
    assert int(bn_b.num_batches_tracked) == 2
    plain.eval(), synced.eval()
    torch.testing.assert_close(synced(x), plain(x))  # eval: the running statistics


def _copy(module):
    import copy

    return copy.deepcopy(module)


# ------------------------------------------------------------------- 2 processes, the real CLI


DISCOVER = dict(
    image_size=64,
    keypoints=3,
    width=0.0625,
    epochs=2,
    steps_per_epoch=3,
    batch_size=4,
    frame_gap=2,
    curriculum_epoch=1,  # the separation and rotation terms run in the second epoch
    overlay_samples=1,
    recon_loss="mse",
    lr=2e-3,
    **FRAME_MODE,
)


@pytest.fixture(scope="module")
def segmented(tmp_path_factory):
    """A one-train-video synthetic project whose segment stage has run."""
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.config import load_project
    from pipeline.runner import Runner

    root = tmp_path_factory.mktemp("ddp")
    path = make_dataset(root, SynthConfig(frames=24, videos=2, width=64, height=64, seed=5))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["stages"] = {"discover": DISCOVER}
    path.write_text(yaml.safe_dump(data))
    Runner(load_project(path)).run(until="segment")
    return path


def test_two_processes_write_one_model_and_match_one_process(segmented):
    from pipeline.config import load_project
    from pipeline.runner import Runner
    from stages.discover.inference import load_model

    project = load_project(segmented)
    out = project.workdir / "discover"
    # The 1-process reference: the same stage, in this process (one torch thread: conftest).
    (single,) = Runner(project).run(stage="discover")
    ref_history = pd.read_parquet(out / "history.parquet")
    ref_model, _ = load_model(out / "model.pt")

    launch(["-m", "pipeline", "run", str(segmented), "--stage", "discover", "--force"])

    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["info"]["processes"] == 2 and manifest["info"]["batch_per_process"] == 2
    assert manifest["finished"] > single["finished"]  # rewritten by the 2-process run
    assert sorted(p.name for p in project.workdir.rglob("model.pt")) == ["model.pt"]
    # No per-rank cache or checkpoint is left behind, and rank 1 wrote nothing of its own.
    names = {p.name for p in out.iterdir()}
    assert {"model.pt", "history.parquet", "config.json", "manifest.json"} <= names
    assert not [n for n in names if n.startswith(("cache", "checkpoints")) or "running" in n]
    assert [o["path"] for o in manifest["outputs"] if o["path"].endswith(".png")] == [
        "discover/loss.png",
        "discover/overlays/epoch_001.png",
        "discover/overlays/epoch_002.png",
    ]

    history = pd.read_parquet(out / "history.parquet")
    assert len(history) == len(ref_history) == 6
    np.testing.assert_allclose(history["loss"], ref_history["loss"], rtol=CLI_LOSS_RTOL)
    scale = float(ref_history["loss"].abs().max())  # each term, against the loss it is part of
    for col in ("reconstruction", "separation", "equivariance"):
        np.testing.assert_allclose(history[col], ref_history[col], atol=CLI_LOSS_RTOL * scale)
    assert history["separation"].iloc[-1] > 0 and history["equivariance"].iloc[-1] > 0
    model, _ = load_model(out / "model.pt")
    assert max_difference(model.state_dict(), ref_model.state_dict()) < CLI_PARAM_ATOL
    fresh = {(s.stage, s.video): s.state for s in Runner(project).status_table()}
    assert fresh[("discover", None)] == "fresh"


# -------------------------------------------------------- 2 processes: interrupted, then resumed


def resume_worker(video: str, masks: str, out_dir: str, result: str) -> None:
    """One rank: train until step 4 stops it, then resume to the end; rank 0 saves the result."""
    torch.set_num_threads(1)
    cfg = _resume_config()
    data = build_training_data([VideoSource("ell", Path(video), Path(masks))], cfg, n_agents=2)
    data.fingerprint = "ellipses"

    class Stop(Exception):
        pass

    def stop_at_4(step, _values):
        if step == 4:
            raise Stop

    try:
        train(data, cfg, Path(out_dir), on_step=stop_at_4, plots=False)
    except Stop:
        pass
    # Every rank finds the checkpoint of step 4 and goes on from there.
    assert load_checkpoint(Path(out_dir) / "checkpoints" / "last.pt")["step"] == 4
    seen: list[int] = []
    res = train(data, cfg, Path(out_dir), on_step=lambda s, _: seen.append(s), plots=False)
    if int(os.environ["RANK"]) == 0:
        torch.save(
            {
                "history": res.history.to_dict("list"),
                "model": res.model.state_dict(),
                "steps_after_resume": seen,
            },
            result,
        )


def _resume_config() -> DiscoverConfig:
    return tiny_config(epochs=2, steps_per_epoch=4, checkpoint_every=2, curriculum_epoch=1)


def test_interrupted_two_process_run_resumes_to_the_single_process_result(ellipse_video, tmp_path):
    video, masks = ellipse_video
    result = tmp_path / "result.pt"
    code = (
        "import sys; from tests.stages.discover.test_ddp import resume_worker; "
        "resume_worker(*sys.argv[1:])"
    )
    launch(["-c", code, str(video), str(masks), str(tmp_path / "out"), str(result)])
    got = torch.load(result, weights_only=True)
    assert got["steps_after_resume"] == [5, 6, 7, 8]
    assert not (tmp_path / "out" / "loss.png").exists()  # plots=False on every rank

    cfg = _resume_config()
    data = build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)
    data.fingerprint = "ellipses"
    ref = train(data, cfg, tmp_path / "single", plots=False)
    hist = pd.DataFrame(got["history"])
    assert hist["step"].tolist() == list(range(1, 9))
    np.testing.assert_allclose(hist["loss"], ref.history["loss"], rtol=LOSS_RTOL, atol=1e-7)
    assert max_difference(got["model"], ref.model.state_dict()) < PARAM_ATOL
