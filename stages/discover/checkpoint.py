"""The trainer's files: the resumable checkpoint and the final ``model.pt``.

Checkpoints (``<out_dir>/checkpoints/last.pt``, :func:`checkpoint_state`) hold the model,
optimiser, grad-scaler and torch random states, the step, the training and wall seconds and the
history so far. They hold only tensors and plain containers and load with
``torch.load(..., weights_only=True)`` (:func:`load_checkpoint`). One is resumed only when its
key (:func:`resume_key`: the config less :data:`stages.discover.NON_MATH_FIELDS` and the budget
settings, plus the resolved total of steps unless the learning rate is constant, plus the data
fingerprint) matches (:func:`resumable`).

``model.pt`` (:func:`model_file`) holds the trained weights, the resolved model config and the
training facts; :func:`stages.discover.inference.load_model` reads it.
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from pipeline.store import ArtifactError, atomic_path, canonical_json, hash_text
from stages.discover import HISTORY_COLUMNS, NON_MATH_FIELDS, DiscoverConfig

if TYPE_CHECKING:
    from stages.discover.train import TrainResult

CHECKPOINT_FORMAT = "bkind-discover-checkpoint/1"
MODEL_FORMAT = "bkind-discover-model/1"


def json_config(cfg: DiscoverConfig) -> dict[str, Any]:
    """The config as plain JSON types (tuples become lists)."""
    d = dataclasses.asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def resume_key(cfg: DiscoverConfig, fingerprint: str, total: int) -> str:
    """Hash of everything that determines the training trajectory.

    Parameters
    ----------
    cfg
        The stage config.
    fingerprint
        The training data's fingerprint.
    total
        The resolved budget (:meth:`DiscoverConfig.total_steps`). The budget settings
        (``steps``, ``minutes``, ``epochs``) count only through it: ``steps: auto`` resolves
        differently on a CPU and on CUDA, and ``minutes`` only says where to stop. Under a
        constant learning rate the total does not shape the steps either, so a longer budget
        continues the same run; under ``cosine`` it sets the decay and is part of the key.
    """
    d = json_config(cfg)
    for k in (*NON_MATH_FIELDS, "steps", "minutes", "epochs"):
        d.pop(k)
    if cfg.schedule != "constant":
        d["total_steps"] = total
    return hash_text(canonical_json([d, fingerprint]))


def _rng_state(device: str) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if device == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any], device: str) -> None:
    torch.set_rng_state(state["torch"])
    if device == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


def _history_tensors(rows: list[dict[str, float]]) -> dict[str, torch.Tensor]:
    return {c: torch.tensor([r[c] for r in rows], dtype=torch.float64) for c in HISTORY_COLUMNS}


def _history_rows(t: dict[str, torch.Tensor]) -> list[dict[str, float]]:
    n = len(t["step"])
    return [{c: t[c][i].item() for c in HISTORY_COLUMNS} for i in range(n)]


def checkpoint_state(
    key: str,
    mcfg: dict[str, Any],
    net: nn.Module,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    device: str,
    step: int,
    elapsed: float,
    wall: float,
    rows: list[dict[str, float]],
) -> dict[str, Any]:
    """The content of a checkpoint after ``step`` optimiser steps (``rows``: their history).

    ``elapsed`` is the seconds spent in the steps (the history's ``seconds``), ``wall`` the
    wall seconds of the training loop so far (what ``minutes`` limits).
    """
    return {
        "format": CHECKPOINT_FORMAT,
        "key": key,
        "model": net.state_dict(),
        "optimizer": opt.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else {},
        "rng": _rng_state(device),
        "step": step,
        "elapsed": elapsed,
        "wall": wall,
        "history": _history_tensors(rows),
        "config": mcfg,
    }


def resumable(ck: Any, key: str) -> bool:
    """Whether a loaded checkpoint was written for the training that ``key`` identifies."""
    return isinstance(ck, dict) and ck.get("format") == CHECKPOINT_FORMAT and ck.get("key") == key


def restore(
    ck: dict[str, Any],
    net: nn.Module,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    device: str,
) -> tuple[int, float, float, list[dict[str, float]]]:
    """Load a checkpoint's states into ``net``, ``opt``, ``scaler`` and torch's generators.

    Returns
    -------
    The steps taken, the training seconds, the wall seconds and the history rows so far.
    """
    net.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    if ck.get("scaler"):
        scaler.load_state_dict(ck["scaler"])
    _set_rng_state(ck["rng"], device)
    # A checkpoint written before the wall time was kept counts its step seconds instead.
    wall = float(ck.get("wall", ck["elapsed"]))
    return int(ck["step"]), float(ck["elapsed"]), wall, _history_rows(ck["history"])


def save_checkpoint(path: Path, obj: dict[str, Any]) -> None:
    """``torch.save`` atomically."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (a checkpoint cannot run code).

    Raises
    ------
    ArtifactError
        Naming the file, when it is not a readable checkpoint (truncated, overwritten, or
        holding objects that ``weights_only`` refuses).
    """
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:
        first_line = (str(exc).splitlines() or [""])[0]
        raise ArtifactError(
            f"{path}: not a readable checkpoint ({type(exc).__name__}: {first_line})"
        ) from exc


def model_file(result: TrainResult) -> dict[str, Any]:
    """The content of ``model.pt``: weights, resolved config and training facts."""
    state = {k: v.detach().cpu().contiguous() for k, v in result.model.state_dict().items()}
    return {
        "format": MODEL_FORMAT,
        "model": state,
        "config": result.model_config,
        "meta": result.info,
    }
