"""Stable inference API of a trained discovery model (used by the heatmaps stage).

>>> model, config = load_model(workdir / "discover" / "model.pt", "cpu")
>>> out = predict(model, config, frames, label_maps, n_agents=2)
>>> out["x"].shape          # (B, N, K), pixels of the original frame

Agents: with ``masking: per_agent`` (or ``input: crop``) axis N holds agent slots 1..n_agents
(``out["agents"] == [1, 2, ...]``); with ``masking: none`` and whole frames the single B-KinD
"agent" is the whole frame, reported as agent **0** (``out["agents"] == [0]``, N = 1), so it never
collides with a real agent slot in the heatmaps table.

Coordinates: pixel centres at integer coordinates, x = column, y = row of the original frame.
Every resize, pad, crop and rotation is undone exactly (:mod:`stages.discover.geometry`), and the
covariance is mapped with the same affine map (``A C A^T``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.errors import BkindError
from stages.discover.checkpoint import MODEL_FORMAT, load_checkpoint
from stages.discover.geometry import (
    Affine,
    Pose,
    agent_crop,
    letterbox_image,
    mask_pose,
    warp_labels,
)
from stages.discover.model import BKinD, Keypoints


class ModelFileError(BkindError):
    """A file is not a discovery model."""


def load_model(path: str | Path, device: str = "cpu") -> tuple[BKinD, dict[str, Any]]:
    """Load ``model.pt`` safely (``torch.load(..., weights_only=True)``).

    Returns
    -------
    The model in eval mode on ``device``, and its resolved config dict (the stage config plus
    ``n_copies``, ``n_agents``, the resolved ``crop_size`` and ``recon_loss_used``).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: model file does not exist")
    try:
        ck = load_checkpoint(path)
    except Exception as exc:
        raise ModelFileError(f"{path}: not a loadable model file ({exc})") from exc
    if not isinstance(ck, dict) or ck.get("format") != MODEL_FORMAT:
        raise ModelFileError(
            f"{path}: not a discovery model (format {ck.get('format') if isinstance(ck, dict) else None!r})"
        )
    config = dict(ck["config"])
    # The trained weights replace any initialisation: never look for pretrained files here.
    model = BKinD({**config, "weights": "none"})
    model.load_state_dict(ck["model"])
    model.to(device).eval()
    return model, config


def _to_input_pixels(kp: Keypoints, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised keypoints -> network-input pixels: points (..., 2) and covariances (..., 2, 2)."""
    mu = kp.mu.double().cpu().numpy()
    cov = kp.cov.double().cpu().numpy()
    return (mu + 1.0) * size / 2.0 - 0.5, cov * (size / 2.0) ** 2


@torch.no_grad()
def _keypoints(model: BKinD, images: np.ndarray, masks: np.ndarray | None) -> Keypoints:
    device = next(model.parameters()).device
    x = (
        torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float()
        / 255.0
    )
    m = None if masks is None else torch.from_numpy(masks).to(device)
    _, kp = model.keypoints(x, m)
    return kp


def predict(
    model: BKinD,
    config: dict[str, Any],
    frames: np.ndarray,
    label_maps: np.ndarray,
    n_agents: int,
    tracks: dict[str, np.ndarray] | None = None,
    reduced: list[dict] | None = None,
) -> dict[str, np.ndarray]:
    """Keypoints of a batch of frames, in original frame pixels.

    Parameters
    ----------
    model, config
        From :func:`load_model`.
    frames
        (B, H, W, 3) uint8 RGB frames of one video.
    label_maps
        (B, H, W) integer label maps (0 background, n = agent slot n), as in the masks contract.
    n_agents
        Agent slots to report (1..n_agents).
    tracks
        Crop mode only: ``{"cx", "cy", "angle", "heading"}`` arrays (B, n_agents) of the segment
        tracks' columns, giving the crop centre (frame pixels), long-axis angle and heading
        (radians, from +x towards +y, y down) instead of the pose computed from the label map;
        NaN = agent absent. ``heading`` is needed, and the whole argument required, when the
        model was trained with ``align: heading`` (the heading's sign comes from the motion
        over time, which one frame's label map cannot give); otherwise it may be left out.
    reduced
        Crop mode only: per frame, the dict of :func:`stages.discover.geometry.reduce_frame`
        made in advance (the same result as without it, sooner).

    Returns
    -------
    dict with ``x``, ``y``, ``confidence``, ``var_x``, ``var_y``, ``cov_xy`` (B, N, K) float32 and
    ``present`` (B, N) bool (an absent agent has NaN values), and ``agents`` (N,) int16 (see the
    module docstring). ``confidence`` is the maximum of the normalised (softmax) heatmap.
    """
    frames = np.asarray(frames)
    label_maps = np.asarray(label_maps)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"predict: frames must be (B, H, W, 3) uint8, got {frames.shape} {frames.dtype}"
        )
    if label_maps.shape != frames.shape[:3]:
        raise ValueError(
            f"predict: label_maps shape {label_maps.shape} does not match frames {frames.shape[:3]}"
        )
    size, k = int(config["image_size"]), int(config["keypoints"])
    b = len(frames)
    per_agent = config["masking"] == "per_agent"
    if config["input"] == "crop":
        if config["align"] == "heading":
            missing = (
                ["tracks"] if tracks is None else [c for c in _TRACK_COLUMNS if c not in tracks]
            )
            if missing:
                raise ValueError(
                    f"predict: the model was trained with align: heading; pass tracks with "
                    f"{', '.join(_TRACK_COLUMNS)} (missing: {', '.join(missing)})"
                )
        agents = np.arange(1, n_agents + 1, dtype=np.int16)
        jobs: list[tuple[int, int, Affine]] = []
        crops, owns = [], []
        for i in range(b):
            # Frame i's area-reduced copy, shared by its agents' crops.
            shared: dict = {} if reduced is None else reduced[i]
            for a in range(1, n_agents + 1):
                pose = _pose(label_maps[i], a, i, tracks)
                if pose is None:
                    continue
                img, own, affine = agent_crop(
                    frames[i],
                    label_maps[i],
                    a,
                    pose,
                    float(config["crop_size"]),
                    size,
                    config["align"],
                    bool(config.get("isolate", False)),  # models from before the option
                    shared,
                )
                jobs.append((i, a - 1, affine.inverse()))
                crops.append(img)
                owns.append(own)
        out = _empty(b, n_agents, k)
        if jobs:
            masks = np.stack(owns)[:, None].astype(bool) if per_agent else None
            kp = _keypoints(model, np.stack(crops), masks)
            pts, covs = _to_input_pixels(kp, size)
            for j, (i, n, inv) in enumerate(jobs):
                _fill(
                    out, i, n, inv.apply(pts[j, 0]), inv.apply_cov(covs[j, 0]), kp.confidence[j, 0]
                )
        out["agents"] = agents
        return out
    imgs, labs = [], []
    for i in range(b):
        img, affine = letterbox_image(frames[i], size, bool(config["letterbox"]))
        imgs.append(img)
        lab = np.where(label_maps[i] <= n_agents, label_maps[i], 0).astype(np.uint8)
        labs.append(warp_labels(lab, affine, size))
    inv = affine.inverse()
    if per_agent:
        lab = np.stack(labs)
        masks = lab[:, None] == np.arange(1, n_agents + 1)[None, :, None, None]
        agents = np.arange(1, n_agents + 1, dtype=np.int16)
    else:
        masks, agents = None, np.zeros(1, dtype=np.int16)
    kp = _keypoints(model, np.stack(imgs), masks)
    pts, covs = _to_input_pixels(kp, size)
    out = _empty(b, len(agents), k)
    present = kp.present.cpu().numpy()
    for i in range(b):
        for n in range(len(agents)):
            if present[i, n]:
                _fill(
                    out, i, n, inv.apply(pts[i, n]), inv.apply_cov(covs[i, n]), kp.confidence[i, n]
                )
    out["agents"] = agents
    return out


_TRACK_COLUMNS = ("cx", "cy", "angle", "heading")


def _pose(
    labels: np.ndarray, agent: int, i: int, tracks: dict[str, np.ndarray] | None
) -> Pose | None:
    if tracks is None:
        return mask_pose(labels == agent)
    cx, cy, th = (float(np.asarray(tracks[c])[i, agent - 1]) for c in ("cx", "cy", "angle"))
    heading = float(np.asarray(tracks["heading"])[i, agent - 1]) if "heading" in tracks else np.nan
    if not np.isfinite([cx, cy, th]).all():
        return None
    return Pose(cx, cy, th, float("nan"), heading)


def _empty(b: int, n: int, k: int) -> dict[str, np.ndarray]:
    out = {
        c: np.full((b, n, k), np.nan, np.float32)
        for c in ("x", "y", "confidence", "var_x", "var_y", "cov_xy")
    }
    out["present"] = np.zeros((b, n), bool)
    return out


def _fill(
    out: dict[str, np.ndarray], i: int, n: int, pts: np.ndarray, cov: np.ndarray, conf: torch.Tensor
) -> None:
    out["x"][i, n], out["y"][i, n] = pts[:, 0], pts[:, 1]
    out["var_x"][i, n], out["var_y"][i, n], out["cov_xy"][i, n] = (
        cov[:, 0, 0],
        cov[:, 1, 1],
        cov[:, 0, 1],
    )
    out["confidence"][i, n] = conf.float().cpu().numpy()
    out["present"][i, n] = True


def tracks_by_frame(table: Any, n_agents: int) -> dict[str, np.ndarray]:
    """A segment tracks table as ``{"cx", "cy", "angle", "heading"}`` arrays (F, n_agents).

    Row f, column n holds frame f, agent slot n + 1; frames or agents without a row are NaN.
    The result, indexed by a batch's frame numbers (:func:`select_tracks`), is ``predict``'s
    ``tracks`` argument.
    """
    df = table.to_pandas() if hasattr(table, "to_pandas") else table
    missing = [c for c in ("frame", "agent", *_TRACK_COLUMNS) if c not in df.columns]
    if missing:
        raise ValueError(f"tracks_by_frame: the tracks table lacks {', '.join(missing)}")
    frame = df["frame"].to_numpy(np.int64)
    agent = df["agent"].to_numpy(np.int64)
    n = int(frame.max()) + 1 if len(frame) else 0
    keep = (agent >= 1) & (agent <= n_agents) & (frame >= 0)
    out = {}
    for c in _TRACK_COLUMNS:
        arr = np.full((n, n_agents), np.nan)
        arr[frame[keep], agent[keep] - 1] = df[c].to_numpy(np.float64)[keep]
        out[c] = arr
    return out


def select_tracks(
    tracks: dict[str, np.ndarray] | None, frames: np.ndarray
) -> dict[str, np.ndarray] | None:
    """The rows of :func:`tracks_by_frame` arrays for a batch's frame numbers (NaN past the end)."""
    if tracks is None:
        return None
    frames = np.asarray(frames, dtype=np.int64)
    out = {}
    for c, arr in tracks.items():
        inside = (frames >= 0) & (frames < len(arr))
        rows = np.full((len(frames), arr.shape[1]), np.nan)
        rows[inside] = arr[frames[inside]]
        out[c] = rows
    return out
