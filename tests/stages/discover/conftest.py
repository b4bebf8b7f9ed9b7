"""Tiny moving-animal videos for the discovery tests (made on the fly, a few KB)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.masks import MASKS_SCHEMA, encode_label_map
from stages.discover import DiscoverConfig


def render_ellipses(n_frames: int, size: int, agents: int = 2, seed: int = 0, absent: tuple = ()):
    """Frames (n, size, size, 3) uint8 and label maps (n, size, size) of moving two-tone ellipses.

    Each animal has a bright head end, so its pose is visible; ``absent`` lists (frame, agent)
    pairs where that agent is not drawn (an empty mask).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    background = (40 + 20 * np.sin(xx / 5.0) * np.cos(yy / 7.0)).astype(np.float32)
    start = rng.uniform(0.3, 0.7, (agents, 2)) * size
    phase = rng.uniform(0, 2 * np.pi, agents)
    frames = np.zeros((n_frames, size, size, 3), np.uint8)
    labels = np.zeros((n_frames, size, size), np.uint8)
    for f in range(n_frames):
        img = background.copy()
        for a in range(agents):
            if (f, a + 1) in absent:
                continue
            t = f / 10.0 + phase[a]
            cx = start[a, 0] + 0.18 * size * np.cos(t + a)
            cy = start[a, 1] + 0.18 * size * np.sin(1.3 * t)
            ang = np.degrees(t * 0.8)
            body = np.zeros((size, size), np.uint8)
            axes = (max(3, size // 7), max(2, size // 16))
            cv2.ellipse(body, (int(cx), int(cy)), axes, ang, 0, 360, 1, -1)
            head = np.zeros_like(body)
            hx = cx + 0.6 * axes[0] * np.cos(np.radians(ang))
            hy = cy + 0.6 * axes[0] * np.sin(np.radians(ang))
            cv2.circle(head, (int(hx), int(hy)), max(1, axes[1]), 1, -1)
            img[body > 0] = 150
            img[(head > 0) & (body > 0)] = 240
            labels[f][body > 0] = a + 1
        frames[f] = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)[..., None]
    return frames, labels


def write_video(
    folder: Path, video_id: str, frames: np.ndarray, labels: np.ndarray
) -> tuple[Path, Path]:
    """Write frames as a PNG folder and the label maps as a masks Parquet file."""
    vdir = folder / "videos" / video_id
    vdir.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(frames):
        cv2.imwrite(str(vdir / f"{i:05d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    masks = folder / "gt" / f"{video_id}.masks.parquet"
    masks.parent.mkdir(parents=True, exist_ok=True)
    h, w = labels.shape[1:]
    table = pa.table(
        {
            "video_id": [video_id] * len(labels),
            "frame": np.arange(len(labels), dtype=np.int32),
            "height": np.full(len(labels), h, np.int32),
            "width": np.full(len(labels), w, np.int32),
            "labels_png": [encode_label_map(lab) for lab in labels],
        },
        schema=MASKS_SCHEMA,
    )
    pq.write_table(table, masks)
    return vdir, masks


@pytest.fixture(scope="session")
def ellipse_video(tmp_path_factory) -> tuple[Path, Path]:
    """A 48-frame, 64x64 two-animal video (PNG folder) and its masks; agent 2 leaves at 10-12."""
    root = tmp_path_factory.mktemp("ellipses")
    frames, labels = render_ellipses(48, 64, absent=((10, 2), (11, 2), (12, 2)))
    return write_video(root, "ell", frames, labels)


@pytest.fixture(autouse=True)
def _one_thread():
    """The CI box is shared: one torch thread keeps these small models fast and predictable."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


#: Whole frames with every loss term on, so the tests exercise all of them (the stage's
#: defaults use heading-aligned crops and the reconstruction loss only).
FRAME_MODE = dict(
    input="frame",
    target_scale=1.0,
    grad_weight=0.5,
    separation_weight=0.05,
    equivariance_weight=1.0,
    augment_rotate=0.0,
    augment_brightness=0.0,
)


#: The ``stages.discover`` section of a tiny project that runs the real stage in seconds.
TINY_STAGE = dict(
    image_size=32, keypoints=3, epochs=1, steps_per_epoch=2, batch_size=2, overlay_samples=1
)


def tiny_config(**kw) -> DiscoverConfig:
    """A config small enough for CPU tests."""
    base = dict(
        keypoints=3,
        image_size=32,
        width=0.0625,
        batch_size=4,
        epochs=1,
        steps_per_epoch=10,
        frame_gap=2,
        curriculum_epoch=0,
        overlay_samples=2,
        lr=2e-3,
        **FRAME_MODE,
    )
    base.update(kw)
    return DiscoverConfig(**base)


class Interrupted(Exception):
    """Raised by :func:`interrupt_at` to cut a training run short, as a crash would."""


def interrupt_at(stop_step: int, exc: type[BaseException] = Interrupted):
    """An ``on_step`` callback for ``train`` that raises ``exc`` once step ``stop_step`` ends."""

    def on_step(step: int, _values) -> None:
        if step == stop_step:
            raise exc

    return on_step
