"""Key frames from the MP4 sample table, and sampling just after them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.keyframes import key_frames
from pipeline.video import AFTER_KEY, key_frame_plan, sample_frames

W, H, N, GOP = 64, 48, 1200, 200


def bar_video(path, n: int = N, gop: int = GOP, fourcc: str = "mp4v"):
    """A video whose bottom rows are a progress bar: frame i lights ``i * W / n`` columns."""
    writer = cv2.VideoWriter(
        str(path),
        cv2.CAP_FFMPEG,
        cv2.VideoWriter_fourcc(*fourcc),
        25,
        (W, H),
        [cv2.VIDEOWRITER_PROP_GOP_SIZE, gop],
    )
    if not writer.isOpened():
        pytest.skip(f"OpenCV cannot write {fourcc} here")
    for i in range(n):
        f = np.full((H, W, 3), 100, np.uint8)
        f[10:20, i % 60 : i % 60 + 4] = 200
        f[40:, :] = 0
        f[40:, : int(i * W / n)] = 255
        writer.write(f)
    writer.release()
    return path


def bar_position(gray: np.ndarray, n: int = N) -> float:
    return float((gray[44] > 128).sum() * n / W)


@pytest.fixture(scope="module")
def mp4(tmp_path_factory):
    return bar_video(tmp_path_factory.mktemp("kf") / "bar.mp4")


def test_key_frames_of_an_mp4_are_its_groups_of_pictures(mp4):
    assert key_frames(mp4) == list(range(0, N, GOP))


def test_key_frames_are_unknown_for_other_containers_and_damaged_files(mp4, tmp_path):
    avi = bar_video(tmp_path / "bar.avi", n=30, fourcc="MJPG")
    assert key_frames(avi) is None  # not an ISO media file
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(mp4.read_bytes()[:200])  # the moov box is gone
    assert key_frames(cut) is None
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00\x00\x00\x01free" + b"\xff" * 64)  # a box size that lies
    assert key_frames(junk) is None
    assert key_frames(tmp_path) is None  # a folder


def test_key_frame_plan_starts_each_interval_just_after_its_key_frame():
    keys = list(range(0, N, GOP))
    ideal = [int(i) for i in np.linspace(0, N - 1, 12).round()]
    runs = key_frame_plan(ideal, keys, 0, N)
    assert runs == [[k + AFTER_KEY, k + AFTER_KEY + 32] for k in keys]
    # a clip that starts between key frames: its first run starts at the clip's first frame
    runs = key_frame_plan([i + 150 for i in ideal if i + 150 < N], keys, 150, N)
    assert runs[0][0] == 150 and runs[1][0] == 200 + AFTER_KEY
    assert key_frame_plan(ideal, None, 0, N) is None  # key frames unknown
    assert key_frame_plan(ideal, [0], 0, N) is None  # one interval cannot spread 12 samples
    # key frames every 12 frames: seeking anywhere is cheap, and the plan would cost more
    assert key_frame_plan(ideal, list(range(0, N, 12)), 0, N) is None


def test_sample_frames_reads_the_planned_frames(mp4):
    frames = sample_frames(mp4, 12)
    ideal = [int(i) for i in np.linspace(0, N - 1, 12).round()]
    planned = [p for run in key_frame_plan(ideal, key_frames(mp4), 0, N) for p in run]
    got = [bar_position(f) for f in frames]
    # the bar moves 1 column per 18.75 frames: each sample is within a column of its plan
    assert len(got) == len(planned)
    assert all(abs(g - p) <= N / W for g, p in zip(got, planned, strict=True)), (got, planned)
