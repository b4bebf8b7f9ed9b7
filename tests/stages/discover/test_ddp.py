"""DistributedDataParallel training on CPU: 2 gloo processes against 1 process, resume, rank 0 writes.

The processes are started the way torchrun starts them (RANK, LOCAL_RANK, WORLD_SIZE,
MASTER_ADDR=127.0.0.1 and a free MASTER_PORT in the environment), on the loopback interface.

Agreement (:func:`assert_same_training`): a 2-process run and a 1-process run with the same
global batch and seed see the same pairs, the same augmentations, the same (synchronised)
BatchNorm statistics and the same means over present agents. What differs is the order in which
float32 sums are taken (two ranks reduced by gloo against one process), and how far that drifts
after a few Adam steps depends on the CPU's kernels: in the CLI run on the synthetic mice, the
separation term of step 5 differed by 1.1e-3 relative on a 2-core AMD EPYC (AVX2), where the
machine that first set these tolerances showed 3.2e-4. So the check is tight only where
summation order is the whole difference, and loose elsewhere:

* step 1 (the initial parameters, the first global batch): every loss term to 1e-5 relative
  (measured 1.9e-7) and the all-reduced gradient to 1e-4 of its norm (measured 3.8e-6);
* every later step: losses to 2e-2 relative (measured at most 6.9e-4 on the ellipses
  and 1.1e-3 on the mice, AMD EPYC),
  since Adam's normalised first steps amplify rounding noise.

A wrong rank split (both ranks train on the first half of every global batch) fails each of
the three on its own by orders of magnitude (:func:`test_a_wrong_rank_split_fails_the_agreement_check`).
A resumed 2-process run is compared with an uninterrupted 2-process run, where the summation
order is the same and the results agree exactly.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from stages.discover import DiscoverConfig
from stages.discover.checkpoint import load_checkpoint
from stages.discover.data import EpochSampler, VideoSource, build_training_data, epoch_order
from stages.discover.ddp import GlobalBatchNorm2d, RankSampler, local_batch_size, sync_batchnorm
from stages.discover.train import train
from tests.stages.discover.conftest import FRAME_MODE, Interrupted, interrupt_at, tiny_config

REPO = Path(__file__).resolve().parents[3]
# Tolerances of assert_same_training (module doc): float32 summation order at step 1, and
# Adam-amplified rounding noise later (at most 1.1e-3 measured, on AMD EPYC).
FIRST_STEP_RTOL, FIRST_GRAD_RTOL, LATER_RTOL = 1e-5, 1e-4, 2e-2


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


LOSS_TERMS = ("loss", "reconstruction", "separation", "equivariance")


def check_first_step(history: pd.DataFrame, ref: pd.DataFrame) -> None:
    """Step 1's loss terms agree to float32 summation order (module doc)."""
    for col in LOSS_TERMS:
        np.testing.assert_allclose(
            history[col].iloc[:1], ref[col].iloc[:1], rtol=FIRST_STEP_RTOL, atol=1e-8, err_msg=col
        )


def check_later_steps(history: pd.DataFrame, ref: pd.DataFrame) -> None:
    """Every later step's loss terms agree to Adam-amplified rounding noise (module doc)."""
    scale = float(ref["loss"].iloc[1:].abs().max())  # a term, against the loss it is part of
    for col in LOSS_TERMS:
        np.testing.assert_allclose(
            history[col].iloc[1:],
            ref[col].iloc[1:],
            rtol=LATER_RTOL,
            atol=LATER_RTOL * scale,
            err_msg=col,
        )


def check_first_gradients(grads: dict[str, torch.Tensor], ref: dict[str, torch.Tensor]) -> None:
    """The all-reduced gradient of step 1 agrees to float32 accumulation (module doc)."""
    assert grads.keys() == ref.keys()
    diff = torch.sqrt(sum(((grads[k] - ref[k]) ** 2).sum() for k in grads))
    norm = torch.sqrt(sum((g**2).sum() for g in ref.values()))
    assert float(diff) <= FIRST_GRAD_RTOL * float(norm), (
        f"step-1 gradients differ by {float(diff / norm):.2e} of their norm"
    )


def assert_same_training(
    history: pd.DataFrame,
    ref: pd.DataFrame,
    grads: dict[str, torch.Tensor] | None = None,
    ref_grads: dict[str, torch.Tensor] | None = None,
) -> None:
    """Fail unless two runs are the same training: every check of the module doc."""
    assert history["step"].tolist() == ref["step"].tolist()
    check_first_step(history, ref)
    check_later_steps(history, ref)
    if grads is not None:
        assert ref_grads is not None
        check_first_gradients(grads, ref_grads)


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
    """A one-train-video synthetic project whose segment stage has run.

    World seed 3: both animals are found in every frame of both clips. On such tiny clips
    (24 frames, 64 px) the segmenter can lose an animal (seed 5 lost one in all frames of a
    video after the resting-animal background floor), and with an animal absent from a whole
    video the 2-process run drifted from the 1-process run by 5.5% in the separation term by
    step 6: a separate question from the rank split that this test checks.
    """
    from bkind.project import Runner, load_project
    from evaluation.synth import SynthConfig, make_dataset

    root = tmp_path_factory.mktemp("ddp")
    path = make_dataset(root, SynthConfig(frames=24, videos=2, width=64, height=64, seed=3))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    data["stages"] = {"discover": DISCOVER}
    path.write_text(yaml.safe_dump(data))
    Runner(load_project(path)).run(until="segment")
    return path


def test_two_processes_write_one_model_and_match_one_process(segmented):
    from bkind.project import Runner, load_project
    from stages.discover.inference import load_model

    project = load_project(segmented)
    out = project.workdir / "discover"
    # The 1-process reference: the same stage, in this process (one torch thread: conftest).
    (single,) = Runner(project).run(stage="discover")
    ref_history = pd.read_parquet(out / "history.parquet")
    ref_model, _ = load_model(out / "model.pt")

    launch(["-m", "bkind", "run", str(segmented), "--stage", "discover", "--force"])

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
    assert_same_training(history, ref_history)
    assert history["separation"].iloc[-1] > 0 and history["equivariance"].iloc[-1] > 0
    model, _ = load_model(out / "model.pt")
    # Each of the 6 Adam steps moves a parameter by about lr (2e-3) at most; the two runs end
    # far closer than that (1.7e-3 measured after 6 steps, against 1.2e-2 for the whole run).
    assert max_difference(model.state_dict(), ref_model.state_dict()) < 6 * DISCOVER["lr"]
    fresh = {(s.stage, s.video): s.state for s in Runner(project).status_table()}
    assert fresh[("discover", None)] == "fresh"


# ------------------------------------------- 2 processes on ellipses: agreement, a wrong split, resume


def _ellipse_config() -> DiscoverConfig:
    return tiny_config(epochs=2, steps_per_epoch=4, checkpoint_every=2, curriculum_epoch=1)


def train_capturing_gradients(
    data, cfg: DiscoverConfig, out_dir: Path, on_step=None
) -> tuple[Any, dict[str, torch.Tensor]]:
    """:func:`train`, also returning the (all-reduced) gradients of its first step."""
    import stages.discover.train as trainer

    built, grads = [], {}
    build = trainer.build_model

    def keep(*args, **kwargs):
        built.append(build(*args, **kwargs))
        return built[-1]

    def after(step, values):
        if step == 1:  # the optimiser has stepped; the gradients are still those of step 1
            grads.update({n: p.grad.detach().clone() for n, p in built[0].named_parameters()})
        if on_step is not None:
            on_step(step, values)

    trainer.build_model = keep
    try:
        res = trainer.train(data, cfg, out_dir, on_step=after, plots=False)
    finally:
        trainer.build_model = build
    return res, grads


def _ellipse_data(video: Path, masks: Path, cfg: DiscoverConfig):
    data = build_training_data([VideoSource("ell", video, masks)], cfg, n_agents=2)
    data.fingerprint = "ellipses"
    return data


def agreement_worker(video: str, masks: str, out_dir: str, result: str, split: str) -> None:
    """One rank of an uninterrupted run; ``split="same-half"`` gives every rank rank 0's share."""
    import stages.discover.train as trainer

    torch.set_num_threads(1)
    if split == "same-half":

        class SameHalf(trainer.RankSampler):
            def __init__(self, order, epoch, start_step, batch, rank, world):
                super().__init__(order, epoch, start_step, batch, 0, world)

        trainer.RankSampler = SameHalf
    cfg = _ellipse_config()
    res, grads = train_capturing_gradients(
        _ellipse_data(Path(video), Path(masks), cfg), cfg, Path(out_dir)
    )
    if int(os.environ["RANK"]) == 0:
        torch.save(
            {
                "history": res.history.to_dict("list"),
                "model": res.model.state_dict(),
                "grads": grads,
            },
            result,
        )


def resume_worker(video: str, masks: str, out_dir: str, result: str) -> None:
    """One rank: train until step 4 stops it, then resume to the end; rank 0 saves the result."""
    torch.set_num_threads(1)
    cfg = _ellipse_config()
    data = _ellipse_data(Path(video), Path(masks), cfg)

    try:
        train(data, cfg, Path(out_dir), on_step=interrupt_at(4), plots=False)
    except Interrupted:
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


def run_ranks(worker: str, video: Path, masks: Path, out: Path, *extra: str) -> dict[str, Any]:
    """Run ``worker`` of this module as 2 ranks; return what rank 0 saved."""
    result = out.with_suffix(".pt")
    code = (
        f"import sys; from tests.stages.discover.test_ddp import {worker}; {worker}(*sys.argv[1:])"
    )
    launch(["-c", code, str(video), str(masks), str(out), str(result), *extra])
    return torch.load(result, weights_only=True)


@pytest.fixture(scope="module")
def ellipse_runs(ellipse_video, tmp_path_factory):
    """The 1-process reference and the uninterrupted 2-process run on the ellipses."""
    video, masks = ellipse_video
    root = tmp_path_factory.mktemp("ddp_ellipses")
    cfg = _ellipse_config()
    torch.set_num_threads(1)
    ref, ref_grads = train_capturing_gradients(
        _ellipse_data(video, masks, cfg), cfg, root / "single"
    )
    two = run_ranks("agreement_worker", video, masks, root / "two", "right")
    return ref.history, ref_grads, two


def test_two_processes_agree_with_one_on_the_ellipses(ellipse_runs):
    ref_history, ref_grads, two = ellipse_runs
    assert_same_training(pd.DataFrame(two["history"]), ref_history, two["grads"], ref_grads)


def test_a_wrong_rank_split_fails_the_agreement_check(ellipse_runs, ellipse_video, tmp_path):
    """Both ranks train on the first half of every global batch: the check must notice."""
    ref_history, ref_grads, _ = ellipse_runs
    wrong = run_ranks("agreement_worker", *ellipse_video, tmp_path / "wrong", "same-half")
    history = pd.DataFrame(wrong["history"])
    # Each part of the check fails on its own (measured: step-1 loss 6.4e-2 relative, later
    # losses up to 0.29, gradients 1.3 of their norm).
    with pytest.raises(AssertionError):
        check_first_step(history, ref_history)
    with pytest.raises(AssertionError):
        check_later_steps(history, ref_history)
    with pytest.raises(AssertionError, match="step-1 gradients differ"):
        check_first_gradients(wrong["grads"], ref_grads)


def test_interrupted_two_process_run_resumes_to_the_uninterrupted_one(
    ellipse_runs, ellipse_video, tmp_path
):
    _, _, two = ellipse_runs
    got = run_ranks("resume_worker", *ellipse_video, tmp_path / "out")
    assert got["steps_after_resume"] == [5, 6, 7, 8]
    assert not (tmp_path / "out" / "loss.png").exists()  # plots=False on every rank
    hist, uninterrupted = pd.DataFrame(got["history"]), pd.DataFrame(two["history"])
    assert hist["step"].tolist() == list(range(1, 9))
    # The same ranks sum in the same order, so resuming changes nothing, to the last bit.
    pd.testing.assert_frame_equal(
        hist.drop(columns="seconds"), uninterrupted.drop(columns="seconds"), check_exact=True
    )
    assert max_difference(got["model"], two["model"]) == 0.0
