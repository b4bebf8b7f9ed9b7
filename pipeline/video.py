"""Frame-exact, streaming video reading: video files through OpenCV, or folders of frames.

Row ``frame = i`` of every table is the i-th decoded frame of the video, counting from 0.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


class VideoError(ValueError):
    """A video cannot be opened or decoded."""


@dataclass(frozen=True)
class VideoInfo:
    """Basic properties of a video (or frame folder)."""

    path: Path
    n_frames: int
    fps: float
    width: int
    height: int


def _frame_files(path: Path) -> list[Path]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
    if not files:
        raise VideoError(f"{path}: folder contains no image frames ({', '.join(FRAME_SUFFIXES)})")
    return files


def _read_image(path: Path, gray: bool) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise VideoError(f"{path}: cannot read image frame")
    return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def probe(path: str | Path, fps: float | None = None) -> VideoInfo:
    """Frame count, frame rate and size of a video file or frame folder.

    Parameters
    ----------
    path
        Video file or folder of frames.
    fps
        Frame rate to report for a frame folder (default 30) or to override the container's.
    """
    import cv2

    path = Path(path)
    if path.is_dir():
        files = _frame_files(path)
        first = _read_image(files[0], gray=True)
        return VideoInfo(path, len(files), float(fps or 30.0), first.shape[1], first.shape[0])
    if not path.is_file():
        raise VideoError(f"{path}: video does not exist")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise VideoError(f"{path}: cannot open video")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        rate = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if w <= 0 or h <= 0:
        raise VideoError(f"{path}: video reports no frame size (corrupt or unsupported)")
    return VideoInfo(path, n, float(rate), w, h)


def iter_frames(
    path: str | Path, start: int = 0, stop: int | None = None, gray: bool = False
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame_index, image)`` for frames ``start <= i < stop``, one at a time.

    Images are RGB ``uint8`` (H, W, 3), or (H, W) with ``gray=True``. Memory does not grow
    with the video's length.
    """
    import cv2

    path = Path(path)
    if path.is_dir():
        files = _frame_files(path)
        for i in range(start, len(files) if stop is None else min(stop, len(files))):
            yield i, _read_image(files[i], gray)
        return
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open video")
    try:
        i = 0
        # Decode (not seek) up to ``start``: seeking in compressed streams is not frame-exact.
        while stop is None or i < stop:
            ok = cap.grab()
            if not ok:
                break
            if i >= start:
                ok, img = cap.retrieve()
                if not ok:
                    raise VideoError(f"{path}: cannot decode frame {i} (last good frame {i - 1})")
                if gray:
                    yield i, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                else:
                    yield i, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


def read_frames(path: str | Path, indices: Sequence[int], gray: bool = False) -> np.ndarray:
    """Frames at ``indices`` (any order, repeats allowed) as an array (n, H, W[, 3]).

    Decodes sequentially from the smallest to the largest index, keeping only the frames asked for.
    """
    wanted = sorted(set(int(i) for i in indices))
    if not wanted:
        raise ValueError("read_frames: no indices given")
    got: dict[int, np.ndarray] = {}
    for i, img in iter_frames(path, wanted[0], wanted[-1] + 1, gray):
        if i in wanted:
            got[i] = img
    missing = [i for i in wanted if i not in got]
    if missing:
        raise VideoError(f"{path}: frames {missing[:5]} not found (video has fewer frames)")
    return np.stack([got[int(i)] for i in indices])
