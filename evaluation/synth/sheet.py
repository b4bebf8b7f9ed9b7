"""Contact sheet: rendered frames with ground-truth keypoints, skeleton and mask outlines."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from evaluation.synth.behaviour import BEHAVIOURS, OTHER
from evaluation.synth.world import World

# Per-agent overlay colours (RGB), distinct from the animals' coats.
AGENT_COLORS = (
    (255, 60, 60),
    (60, 140, 255),
    (60, 220, 90),
    (255, 200, 40),
    (220, 80, 255),
    (40, 230, 230),
)


def annotate(world: World, frame: int, scale: int = 2) -> np.ndarray:
    """Frame ``frame`` of ``world`` with each agent's mask outline, skeleton and keypoints.

    The frame is upsampled ``scale`` times (nearest neighbour: true pixels) so the overlay
    does not hide the animal. Visible
    keypoints are filled dots, hidden ones (occluded or outside the frame) hollow rings; the
    caption gives the frame number and the focal pair's behaviour.
    """
    fr = world.render(frame)
    h, w = fr.label_map.shape
    img = cv2.resize(fr.rgb, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    labels = cv2.resize(fr.label_map, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    names = {n: k for k, n in enumerate(world.keypoint_names)}

    def px(p: np.ndarray) -> tuple[int, int]:
        # pixel centres sit at integer coordinates, so upsampling maps x to (x + 0.5) * s - 0.5
        return round(((float(p[0]) + 0.5) * scale - 0.5) * 16), round(
            ((float(p[1]) + 0.5) * scale - 0.5) * 16
        )

    for a in range(world.agents):
        color = AGENT_COLORS[a % len(AGENT_COLORS)]
        mask = (labels == a + 1).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, color, 1, cv2.LINE_AA)
        kp = fr.keypoints[a]
        for u, v in world.body.skeleton:
            cv2.line(img, px(kp[names[u]]), px(kp[names[v]]), color, 1, cv2.LINE_AA, 4)
        for k in range(len(kp)):
            if fr.visible[a, k]:
                cv2.circle(img, px(kp[k]), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
                cv2.circle(img, px(kp[k]), 3 * 16, color, 1, cv2.LINE_AA, 4)
            else:
                cv2.circle(img, px(kp[k]), 4 * 16, color, 2, cv2.LINE_AA, 4)
    caption = f"{world.video_id} frame {frame}: {world.labels[frame]}"
    (tw, th), base = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(img, (0, 0), (tw + 8, th + base + 6), (0, 0, 0), -1)
    cv2.putText(
        img, caption, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
    )
    return img


def pick_frames(world: World, per_label: int = 1) -> list[int]:
    """Middle frames of the first bouts of each behaviour (``other`` first)."""
    picks: list[int] = []
    for label in (OTHER, *BEHAVIOURS):
        bouts = [b for b in world.schedule if b.label == label and b.frames >= 3]
        picks += [b.start + b.frames // 2 for b in bouts[:per_label]]
    return picks


def contact_sheet(
    rows: Sequence[tuple[World, Sequence[int]]], path: str | Path | None = None, scale: int = 2
) -> np.ndarray:
    """Tile annotated frames, one row per ``(world, frames)``; optionally save as PNG.

    Returns the sheet as an RGB uint8 array; tiles of a row share the world's frame size,
    rows of different widths are padded on the right.
    """
    strips = []
    for world, frames in rows:
        tiles = [annotate(world, f, scale) for f in frames]
        strips.append(
            np.hstack([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles])
        )
    width = max(s.shape[1] for s in strips)
    sheet = np.vstack(
        [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
    )
    if path is not None:
        from pipeline.store import atomic_path

        with atomic_path(path) as tmp:
            bgr = cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if not ok:
                raise OSError(f"{path}: cannot encode the contact sheet as PNG")
            tmp.write_bytes(buf.tobytes())
    return sheet
