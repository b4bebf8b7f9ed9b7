"""Pictures of the discovery stage: the loss curve and keypoint overlays.

In an overlay each agent has its own colour (its mask is tinted with it) and each keypoint is
drawn as its index number, so a reader can follow keypoint ``k`` of agent ``n`` across pictures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.store import atomic_path

AGENT_COLOURS = (
    "#e41a1c",
    "#377eb8",
    "#4daf4a",
    "#984ea3",
    "#ff7f00",
    "#a65628",
    "#f781bf",
    "#999999",
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    _pyplot().close(fig)
    return path


def loss_curve(history: pd.DataFrame, path: Path) -> Path:
    """Loss (and its terms) against step, log scale."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for col in ("loss", "reconstruction", "separation", "equivariance"):
        v = history[col].to_numpy()
        if np.any(v > 0):
            ax.plot(history["step"], np.where(v > 0, v, np.nan), label=col, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def draw_keypoints(
    ax,
    image: np.ndarray,
    points: np.ndarray,
    present: np.ndarray,
    masks: np.ndarray | None = None,
    agents: np.ndarray | None = None,
) -> None:
    """Draw an image, optional agent masks and keypoints (N, K, 2) on a matplotlib axis."""
    ax.imshow(image)
    n = points.shape[0]
    agents = np.arange(1, n + 1) if agents is None else agents
    if masks is not None:
        # Masks are agent slots 1..M unless they pair up with the drawn agents.
        slots = agents if masks.shape[0] == n else np.arange(1, masks.shape[0] + 1)
        overlay = np.zeros(image.shape[:2] + (4,))
        for i in range(masks.shape[0]):
            rgb = np.array(_hex(AGENT_COLOURS[int(slots[i]) % len(AGENT_COLOURS)]))
            overlay[masks[i].astype(bool)] = (*rgb, 0.25)
        ax.imshow(overlay)
    for i in range(n):
        if not present[i]:
            continue
        colour = AGENT_COLOURS[int(agents[i]) % len(AGENT_COLOURS)]
        for k, (x, y) in enumerate(points[i]):
            ax.text(
                x,
                y,
                str(k),
                color=colour,
                fontsize=7,
                ha="center",
                va="center",
                fontweight="bold",
                bbox={
                    "boxstyle": "circle,pad=0.15",
                    "fc": "white",
                    "ec": colour,
                    "lw": 0.8,
                    "alpha": 0.8,
                },
            )
    ax.set_axis_off()


def _hex(h: str) -> tuple[float, float, float]:
    return tuple(int(h[i : i + 2], 16) / 255 for i in (1, 3, 5))


def overlay_grid(
    path: Path,
    images: list[np.ndarray],
    points: list[np.ndarray],
    present: list[np.ndarray],
    masks: list[np.ndarray | None],
    agents: list[np.ndarray] | None = None,
    title: str = "",
    cols: int = 4,
    panel: float = 3.0,
) -> Path:
    """A grid of keypoint pictures (``panel`` inches each) written to ``path``."""
    plt = _pyplot()
    rows = -(-len(images) // cols)
    cols = min(cols, len(images))
    size = (panel * cols, panel * rows + 0.4)
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for j, ax in enumerate(axes.flat[: len(images)]):
        draw_keypoints(
            ax, images[j], points[j], present[j], masks[j], None if agents is None else agents[j]
        )
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


@torch.no_grad()
def training_overlay(model, data, cfg, device: str, path: Path, epoch: int) -> Path:
    """Keypoints of the current model on a few evenly spaced training samples (network input)."""
    from stages.discover.data import agent_masks

    m = len(data.images)
    rows = np.unique(np.linspace(0, m - 1, min(cfg.overlay_samples, m)).round().astype(int))
    imgs = np.stack([np.asarray(data.images[r]) for r in rows])
    labs = torch.from_numpy(np.stack([np.asarray(data.labels[r]) for r in rows])).to(device)
    masks = agent_masks(labs, data.n_agents, data.mode)
    was_training = model.training
    model.eval()
    x = torch.from_numpy(imgs).to(device).permute(0, 3, 1, 2).float() / 255.0
    _, kp = model.keypoints(x, masks if cfg.masking == "per_agent" else None)
    model.train(was_training)
    s = cfg.image_size
    pts = ((kp.mu.float().cpu().numpy() + 1) * s / 2) - 0.5
    present = kp.present.cpu().numpy()
    mask_np = masks.cpu().numpy()
    if data.mode == "crop":
        agents = [np.array([data.index[r, 2]]) for r in rows]
    elif cfg.masking == "per_agent":
        agents = [np.arange(1, data.n_agents + 1)] * len(rows)
    else:
        agents = [np.array([0])] * len(rows)
    title = f"epoch {epoch}: {cfg.masking}, {cfg.input}, K={cfg.keypoints}"
    return overlay_grid(
        path, list(imgs), list(pts), list(present), list(mask_np), agents, title=title
    )
