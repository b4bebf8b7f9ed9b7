"""Labelled video: the keypoints of each agent drawn in its own colour over the video.

What DeepLabCut's ``create_labeled_video`` and SLEAP's ``sleap-render`` give their users: a
quick visual check that the keypoints sit on the animals and that identities do not swap.
Frames are streamed (memory does not grow with the video's length); the file is MP4 (``mp4v``)
and is written atomically.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from pipeline.formats.pose import Pose
from pipeline.progress import progress
from pipeline.store import atomic_path

log = logging.getLogger(__name__)

# Distinct colours (RGB), one per agent (cycled beyond ten): the matplotlib "tab10" palette.
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def agent_colour(agent_index: int) -> tuple[int, int, int]:
    """RGB colour of agent ``agent_index`` (0-based)."""
    return PALETTE[agent_index % len(PALETTE)]


def draw_pose(image: np.ndarray, xy: np.ndarray, radius: int, labels: bool = True) -> np.ndarray:
    """Draw one frame's keypoints on an RGB image (in place) and return it.

    Parameters
    ----------
    image
        (H, W, 3) uint8 RGB.
    xy
        (n_agents, n_keypoints, 2) pixel coordinates; NaN points are skipped.
    radius
        Dot radius in pixels.
    labels
        Write each agent's number next to the mean of its points.
    """
    import cv2

    for a in range(xy.shape[0]):
        colour = agent_colour(a)
        pts = xy[a][np.isfinite(xy[a]).all(axis=1)]
        for x, y in pts:
            cv2.circle(image, (round(x), round(y)), radius, colour, -1, cv2.LINE_AA)
            cv2.circle(image, (round(x), round(y)), radius, (0, 0, 0), 1, cv2.LINE_AA)
        if labels and len(pts):
            cx, cy = pts.mean(axis=0)
            cv2.putText(
                image,
                str(a + 1),
                (round(cx) + 2 * radius, round(cy) - 2 * radius),
                cv2.FONT_HERSHEY_SIMPLEX,
                max(0.4, radius / 5),
                colour,
                max(1, radius // 3),
                cv2.LINE_AA,
            )
    return image


def write_overlay(
    video: str | Path,
    pose: Pose,
    out_path: str | Path,
    fps: float | None = None,
    radius: int | None = None,
    stop: int | None = None,
) -> Path:
    """Write ``video`` with ``pose`` drawn on every frame to ``out_path`` (MP4).

    Parameters
    ----------
    video
        The source video file or frame folder.
    pose
        Keypoints in pixels of the video frame; frames without a pose row are copied unchanged.
    out_path
        Output ``.mp4`` file.
    fps
        Frame rate of the output (default: the source's).
    radius
        Dot radius (default: 0.6 % of the frame diagonal, at least 2 px).
    stop
        Only frames ``< stop``.

    Returns
    -------
    Path
        ``out_path``.
    """
    from pipeline.video import probe

    info = probe(video, fps)
    if radius is None:
        radius = max(2, round(0.006 * float(np.hypot(info.width, info.height))))
    pose = pose.dense_frames()
    out_path = Path(out_path)
    n = info.n_frames if stop is None else min(stop, info.n_frames)
    with atomic_path(out_path) as tmp:
        # OpenCV picks the container from the file name, so write under a real suffix first.
        work = tmp.with_name(tmp.name + (out_path.suffix or ".mp4"))
        try:
            written = _encode(video, pose, work, info, radius, stop, n)
            if written == 0:
                raise OSError(f"{video}: no frames decoded; nothing written to {out_path}")
            os.replace(work, tmp)
        finally:
            work.unlink(missing_ok=True)
    log.info("wrote %s (%d frames)", out_path, written)
    return out_path


def _encode(video, pose: Pose, work: Path, info, radius: int, stop: int | None, n: int) -> int:
    import cv2

    from pipeline.video import iter_frames

    writer = cv2.VideoWriter(
        str(work), cv2.VideoWriter_fourcc(*"mp4v"), info.fps, (info.width, info.height)
    )
    if not writer.isOpened():
        raise OSError(f"{work}: OpenCV cannot open an MP4 writer")
    written = 0
    try:
        for i, img in progress(iter_frames(video, 0, stop), desc="overlay", total=n):
            frame = np.ascontiguousarray(img)
            if i < pose.n_frames:
                draw_pose(frame, pose.xy[i], radius)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            written += 1
    finally:
        writer.release()
    return written
