"""Frame-exact, streaming video reading: video files through OpenCV, or folders of frames.

Row ``frame = i`` of every table is the i-th decoded frame of the video, counting from 0; in a
folder of frames, the file whose name carries the i-th number from the lowest one
(``frame_2.png`` before ``frame_10.png``; a gap in the numbers is an error, never a shift).
Frames are decoded in order (never by seeking), because seeking in compressed streams is not
frame-exact; only :func:`sample_frames`, which feeds statistics such as a background median,
seeks, and it says so.

When a video file is read to its end, the number of decoded frames is compared with the
count the container reports. Fewer decoded frames than announced means a truncated or corrupt
file: by default that is a :class:`VideoError` naming the file and the last good frame
(``on_mismatch="warn"`` logs it instead). More decoded frames than announced only means the
container's count was an estimate; it is logged.

Every reader takes a path or a :class:`Clip`, a frame range of a file that is read as a video of
its own: its frame ``start`` is frame 0 (a project's ``frames: [start, stop]``).
"""

from __future__ import annotations

import logging
import queue
import re
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.errors import BkindError
from pipeline.keyframes import key_frames

log = logging.getLogger(__name__)

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")


class VideoError(BkindError):
    """A video cannot be opened or decoded."""


@dataclass(frozen=True)
class VideoInfo:
    """Basic properties of a video (or frame folder).

    ``n_frames`` is the container's count for a video file (an estimate for some formats;
    :func:`count_frames` decodes to get the exact number) and the number of image files for a
    frame folder.
    """

    path: Path
    n_frames: int
    fps: float
    width: int
    height: int


@dataclass(frozen=True)
class Clip:
    """Frames ``start <= i < stop`` of a video file or frame folder, renumbered from 0.

    ``stop`` ``None``: to the end of the file.
    """

    path: Path
    start: int = 0
    stop: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        if self.start < 0 or (self.stop is not None and self.stop <= self.start):
            raise ValueError(f"{self.path}: bad frame range [{self.start}, {self.stop})")

    def __str__(self) -> str:
        return f"{self.path} [frames {self.start}:{'' if self.stop is None else self.stop}]"


VideoSource = str | Path | Clip


def source_range(src: VideoSource) -> tuple[Path, int, int | None]:
    """The file, and the absolute frame range that a source covers."""
    if isinstance(src, Clip):
        return src.path, src.start, src.stop
    return Path(src), 0, None


_LAST_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def _frame_files(path: Path) -> list[Path]:
    """The image files of a frame folder in frame order: by the number in their names.

    Frame ``i`` is the file numbered ``first + i`` (``first``: the lowest number, so names may
    count from 0 or from 1). Text order would put ``frame_10.png`` before ``frame_2.png``, and
    a missing file would shift every later frame, so both are refused rather than guessed:

    Raises
    ------
    VideoError
        No image file; a name without a number; names of different patterns (other text
        around the number, or another image type); two files with one number; or a gap,
        naming the first missing frame.
    """
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
    if not files:
        raise VideoError(f"{path}: folder contains no image frames ({', '.join(FRAME_SUFFIXES)})")
    numbered: list[tuple[int, Path]] = []
    patterns: dict[tuple[str, str, str], Path] = {}
    for f in files:
        m = _LAST_NUMBER.search(f.stem)
        if m is None:
            raise VideoError(
                f"{path}: frame file {f.name!r} has no frame number in its name (frames are "
                "ordered by the number in their file names)"
            )
        numbered.append((int(m.group(1)), f))
        patterns.setdefault((f.stem[: m.start()], f.stem[m.end() :], f.suffix.lower()), f)
    if len(patterns) > 1:
        a, b = list(patterns.values())[:2]  # the first file (by name) of two patterns
        raise VideoError(
            f"{path}: frame files follow {len(patterns)} name patterns (e.g. {a.name!r} and "
            f"{b.name!r}); a frame folder must hold one sequence of numbered images"
        )
    numbered.sort(key=lambda t: (t[0], t[1].name))
    first = numbered[0][0]
    for i, ((n, f), (n_next, f_next)) in enumerate(pairwise(numbered)):
        if n_next == n:
            raise VideoError(f"{path}: frame files {f.name!r} and {f_next.name!r} share number {n}")
        if n_next != n + 1:
            raise VideoError(
                f"{path}: frame {i + 1} is missing: no file numbered {n + 1} between "
                f"{f.name!r} and {f_next.name!r} (a gap would shift every later frame)"
            )
    log.debug("%s: %d frames, numbered %d..%d", path, len(numbered), first, numbered[-1][0])
    return [f for _, f in numbered]


def _read_image(path: Path, gray: bool) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise VideoError(f"{path}: cannot read image frame")
    return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def probe(path: VideoSource, fps: float | None = None) -> VideoInfo:
    """Frame count, frame rate and size of a video file or frame folder (or a clip of one).

    Parameters
    ----------
    path
        Video file, folder of frames, or :class:`Clip` (its frame count is that of its range).
    fps
        Frame rate to report for a frame folder (default 30) or to override the container's.

    Raises
    ------
    VideoError
        The video cannot be opened, or a clip starts past the video's last frame.
    """
    if isinstance(path, Clip):
        info = probe(path.path, fps)
        n = info.n_frames if path.stop is None else min(info.n_frames, path.stop)
        if path.start >= n:
            raise VideoError(
                f"{path.path}: the frame range starts at frame {path.start}, but the video has "
                f"{info.n_frames} frames"
            )
        return VideoInfo(info.path, n - path.start, info.fps, info.width, info.height)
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
            raise VideoError(f"{path}: cannot open video (unreadable, corrupt or unsupported)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        rate = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if w <= 0 or h <= 0:
        raise VideoError(f"{path}: video reports no frame size (corrupt or unsupported)")
    return VideoInfo(path, n, float(rate), w, h)


def _check_count(path: Path, decoded: int, reported: int, on_mismatch: str) -> None:
    """Compare the decoded frame count of a full pass with the container's count."""
    if decoded == reported or reported <= 0:
        return
    if decoded < reported:
        msg = (
            f"{path}: decoded only {decoded} of the {reported} frames the container reports; "
            f"last good frame {decoded - 1}: the file is truncated or corrupt after it"
        )
        if on_mismatch == "error":
            raise VideoError(msg)
        log.warning("%s (continuing with %d frames)", msg, decoded)
    else:
        log.info(
            "%s: decoded %d frames, the container reported %d (an estimate); using %d",
            path,
            decoded,
            reported,
            decoded,
        )


def iter_frames(
    path: VideoSource,
    start: int = 0,
    stop: int | None = None,
    gray: bool = False,
    on_mismatch: Literal["error", "warn"] = "error",
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame_index, image)`` for frames ``start <= i < stop``, one at a time.

    Parameters
    ----------
    path
        Video file, folder of frames (in the order of the numbers in their file names), or
        :class:`Clip` (``start``, ``stop`` and the yielded indices then count from the clip's
        first frame).
    start, stop
        Frame range; frames before ``start`` are decoded and dropped (frame-exact).
    gray
        Yield (H, W) grayscale instead of (H, W, 3) RGB ``uint8`` images.
    on_mismatch
        What to do when a pass to the end of a video file decodes fewer frames than the
        container reports (see the module docstring).

    Raises
    ------
    VideoError
        The video cannot be opened, a frame cannot be decoded (naming the last good frame),
        frames of a folder differ in size, or (``on_mismatch="error"``) the file ends early.

    Notes
    -----
    Memory does not grow with the video's length.
    """
    path, offset, end = source_range(path)
    last = None if stop is None else offset + stop
    if end is not None:
        last = end if last is None else min(last, end)
    for i, img in _iter_file(path, offset + start, last, gray, on_mismatch):
        yield i - offset, img


def _iter_file(
    path: Path, start: int, stop: int | None, gray: bool, on_mismatch: str
) -> Iterator[tuple[int, np.ndarray]]:
    """:func:`iter_frames` on a whole file, with absolute frame numbers."""
    import cv2

    if path.is_dir():
        files = _frame_files(path)
        shape = None
        for i in range(start, len(files) if stop is None else min(stop, len(files))):
            img = _read_image(files[i], gray)
            if shape is None:
                shape = img.shape[:2]
            elif img.shape[:2] != shape:
                raise VideoError(
                    f"{files[i]}: frame {i} is {img.shape[1]}x{img.shape[0]}, earlier frames of "
                    f"{path} are {shape[1]}x{shape[0]}"
                )
            yield i, img
        return
    if not path.is_file():
        raise VideoError(f"{path}: video does not exist")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open video (unreadable, corrupt or unsupported)")
    try:
        reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        i = 0
        # Decode (not seek) up to ``start``: seeking in compressed streams is not frame-exact.
        while stop is None or i < stop:
            if not cap.grab():
                if stop is None or i < stop:
                    _check_count(path, i, reported, on_mismatch)
                break
            if i >= start:
                ok, img = cap.retrieve()
                if not ok or img is None:
                    raise VideoError(f"{path}: cannot decode frame {i} (last good frame {i - 1})")
                if img.ndim == 2:
                    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
                yield i, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if gray else cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


def prefetch(iterator: Iterator, size: int = 8) -> Iterator:
    """Run ``iterator`` in a background thread, keeping up to ``size`` items ready.

    OpenCV releases the GIL while decoding, so decoding the next frames overlaps with the
    consumer's work on the current one. Exceptions of the producer are re-raised in the
    consumer; memory is bounded by ``size`` items.
    """
    q: queue.Queue = queue.Queue(maxsize=size)
    done = object()
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in iterator:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # re-raised in the consumer
            q.put(exc)

    thread = threading.Thread(target=produce, daemon=True, name="frame-prefetch")
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def count_frames(path: VideoSource) -> int:
    """Exact number of frames, by decoding a video file to its end (no colour conversion)."""
    import cv2

    if isinstance(path, Clip):
        n = count_frames(path.path)
        return max(0, (n if path.stop is None else min(n, path.stop)) - path.start)
    path = Path(path)
    if path.is_dir():
        return len(_frame_files(path))
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open video (unreadable, corrupt or unsupported)")
    try:
        n = 0
        while cap.grab():
            n += 1
    finally:
        cap.release()
    return n


def read_frames(path: VideoSource, indices: Sequence[int], gray: bool = False) -> np.ndarray:
    """Frames at ``indices`` (any order, repeats allowed) as an array (n, H, W[, 3]).

    Decodes sequentially from the smallest to the largest index, keeping only the frames asked for.
    """
    wanted = sorted(set(int(i) for i in indices))
    if not wanted:
        raise ValueError("read_frames: no indices given")
    if wanted[0] < 0:
        raise ValueError(f"read_frames: negative frame index {wanted[0]}")
    got: dict[int, np.ndarray] = {}
    want = set(wanted)
    for i, img in iter_frames(path, wanted[0], wanted[-1] + 1, gray):
        if i in want:
            got[i] = img
    missing = [i for i in wanted if i not in got]
    if missing:
        raise VideoError(f"{path}: frames {missing[:5]} not found (video has fewer frames)")
    return np.stack([got[int(i)] for i in indices])


def sample_frames(path: VideoSource, n: int, gray: bool = True) -> np.ndarray:
    """About ``n`` frames spread evenly over the whole video (or clip), as (n', H, W[, 3]).

    For statistics (a background median, an intensity threshold), not for per-frame
    results: seeking is not guaranteed frame-exact, and the samples are only near the even
    positions. When the container lists its key frames (MP4 / QuickTime,
    :func:`pipeline.keyframes.key_frames`), each key-frame interval's samples are read just
    after its key frame (:func:`key_frame_plan`), where a seek is cheap. Otherwise it either
    seeks to each sample or decodes the whole file without colour conversion, keeping the
    samples, whichever the first seeks predict to be faster: seeking costs a decode from the
    previous key frame, so it wins for long videos and loses for short ones with sparse key
    frames.
    """
    import time

    import cv2

    info = probe(path)
    total = info.n_frames if info.n_frames > 0 else count_frames(path)
    path, offset, _ = source_range(path)
    if total <= 0:
        raise VideoError(f"{path}: video has no frames")
    idx = [offset + int(i) for i in np.unique(np.linspace(0, total - 1, min(n, total)).round())]
    total += offset  # from here on, frame numbers of the file
    if path.is_dir():
        files = _frame_files(path)
        return np.stack([_read_image(files[i], gray) for i in idx])
    code = cv2.COLOR_BGR2GRAY if gray else cv2.COLOR_BGR2RGB
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open video (unreadable, corrupt or unsupported)")
    got: dict[int, np.ndarray] = {}
    plan = key_frame_plan(idx, key_frames(path), offset, total)
    if plan is not None:
        try:
            frames = _read_plan(cap, plan, code)
        finally:
            cap.release()
        if frames is not None:
            return frames
        log.info("%s: sampling after key frames failed; sampling by position instead", path)
        cap = cv2.VideoCapture(str(path))
    try:
        cap.grab()  # the first grab includes the decoder's start-up
        t0 = time.perf_counter()
        probe_grabs = min(10, total - 1)
        for _ in range(probe_grabs):
            cap.grab()
        t_grab = (time.perf_counter() - t0) / max(1, probe_grabs)
        # Seek cost depends on the distance to the previous key frame: time three mid-video
        # seeks, and seek only when that is clearly cheaper than one sequential pass.
        mid = idx[len(idx) // 2 : len(idx) // 2 + 3]
        t0 = time.perf_counter()
        seek_ok = _seek_read(cap, mid, code, got)
        t_seek = (time.perf_counter() - t0) / max(1, len(mid))
        rest = [i for i in idx if i not in got]
        if seek_ok and t_seek * len(rest) < 0.7 * t_grab * total:
            seek_ok = _seek_read(cap, rest, code, got)
        else:
            seek_ok = False
    finally:
        cap.release()
    if seek_ok:
        return np.stack([got[i] for i in idx])
    return np.stack(_sequential_sample(path, idx, code))


# OpenCV's FFmpeg reader seeks to the key frame before ``target - 16`` and decodes forward,
# so a target this far after a key frame costs that many decodes, not a whole group of
# pictures (measured on the shared fly videos: 33 ms against 200-350 ms per seek).
SEEK_BACKOFF = 16
AFTER_KEY = SEEK_BACKOFF + 2  # two frames of slack for B-frame reordering


def key_frame_plan(
    ideal: list[int], keys: list[int] | None, lo: int, hi: int, spread: int = 32
) -> list[list[int]] | None:
    """Frames to sample near ``ideal``, grouped into runs that each start just after a key frame.

    Each key-frame interval of ``[lo, hi)`` gets as many samples as ``ideal`` puts in it,
    ``spread`` frames apart (less where the interval is short), starting ``AFTER_KEY``
    frames after its key frame: one cheap seek, then decoding forward. ``None`` when there are
    too few key frames for that to spread the samples over the video (under one interval per
    four samples), when they are so dense that a seek anywhere is cheap (intervals under
    ``2 * AFTER_KEY`` frames), or when it would not decode clearly fewer frames than one
    sequential pass.
    """
    if not keys or not ideal:
        return None
    starts = [lo] + [k for k in keys if lo < k < hi]
    if len(starts) * 4 < len(ideal) or np.median(np.diff(starts + [hi])) < 2 * AFTER_KEY:
        return None
    bounds = starts + [hi]
    runs, cost = [], 0
    for j, (a, b) in enumerate(pairwise(bounds)):
        c = sum(a <= i < b for i in ideal)
        if c == 0:
            continue
        first = a if (j == 0 and a not in keys) else a + AFTER_KEY
        first = min(first, b - 1)
        step = max(1, min(spread, (b - first) // c))
        run = [p for p in range(first, first + c * step, step) if p < b]
        runs.append(run)
        back = max([k for k in keys if k <= max(0, first - SEEK_BACKOFF)], default=0)
        cost += first - back + run[-1] - first + 1
    return runs if cost < 0.8 * hi else None


def _read_plan(cap, runs: list[list[int]], code: int) -> np.ndarray | None:
    """Frames of :func:`key_frame_plan`'s runs (a seek per run, then grabs); ``None`` on failure."""
    import cv2

    frames = []
    for run in runs:
        if not cap.set(cv2.CAP_PROP_POS_FRAMES, run[0]):
            return None
        at = run[0]
        for p in run:
            for _ in range(p - at):
                if not cap.grab():
                    return None
            ok, img = cap.read()
            if not ok or img is None:
                return None
            frames.append(cv2.cvtColor(img, code))
            at = p + 1
    return np.stack(frames)


def _seek_read(cap, indices: list[int], code: int, out: dict[int, np.ndarray]) -> bool:
    """Seek to and read each of ``indices`` into ``out``; ``False`` as soon as one fails."""
    import cv2

    for i in indices:
        if not cap.set(cv2.CAP_PROP_POS_FRAMES, i):
            return False
        ok, img = cap.read()
        if not ok or img is None:
            return False
        out[i] = cv2.cvtColor(img, code)
    return True


def _sequential_sample(path: Path, idx: list[int], code: int) -> list[np.ndarray]:
    """Frames at ``idx`` by one sequential pass that converts only the frames kept."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open video (unreadable, corrupt or unsupported)")
    want = set(idx)
    frames = []
    try:
        i = 0
        while i <= idx[-1] and cap.grab():
            if i in want:
                ok, img = cap.retrieve()
                if ok and img is not None:
                    frames.append(cv2.cvtColor(img, code))
            i += 1
    finally:
        cap.release()
    if not frames:
        raise VideoError(f"{path}: no frame could be decoded")
    return frames
