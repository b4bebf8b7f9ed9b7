"""Video reading: frame-exact order, ranges, folders, sampling, and corrupt files."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from pipeline.video import (
    Clip,
    VideoError,
    count_frames,
    iter_frames,
    prefetch,
    probe,
    read_frames,
    sample_frames,
)

W, H, N = 64, 48, 30


def _frame(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 8 * i  # blue channel carries the index (OpenCV writes BGR)
    img[:, : W // 2, 2] = 200
    return img


@pytest.fixture(scope="module")
def avi(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(N):
        writer.write(_frame(i))
    writer.release()
    return path


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames")
    for i in range(N):
        cv2.imwrite(str(path / f"f{i:03d}.png"), _frame(i))
    return path


def test_probe(avi, folder):
    info = probe(avi)
    assert (info.n_frames, info.width, info.height, info.fps) == (N, W, H, 10.0)
    info = probe(folder, fps=25)
    assert (info.n_frames, info.width, info.height, info.fps) == (N, W, H, 25.0)


@pytest.mark.parametrize("source", ["avi", "folder"])
def test_frames_in_order_rgb_and_gray(source, request):
    path = request.getfixturevalue(source)
    frames = list(iter_frames(path))
    assert [i for i, _ in frames] == list(range(N))
    for i, img in frames:
        assert img.shape == (H, W, 3)
        # RGB order: the index is in the third channel, the red half in the first
        assert abs(int(img[:, W // 2 :, 2].mean()) - 8 * i) <= 3
        assert img[:, : W // 4, 0].mean() > 150
    gray = list(iter_frames(path, start=5, stop=9, gray=True))
    assert [i for i, _ in gray] == [5, 6, 7, 8]
    assert gray[0][1].shape == (H, W)


def test_read_frames_random_access(avi):
    out = read_frames(avi, [7, 2, 7, 20])
    assert out.shape == (4, H, W, 3)
    got = [int(round(f[:, W // 2 :, 2].mean() / 8)) for f in out]
    assert got == [7, 2, 7, 20]
    with pytest.raises(VideoError, match="not found"):
        read_frames(avi, [N + 3])


def test_count_and_sample(avi, folder):
    assert count_frames(avi) == N and count_frames(folder) == N
    for path in (avi, folder):
        s = sample_frames(path, 5)
        assert s.shape == (5, H, W)
        means = [m.mean() for m in s]
        assert means == sorted(means)  # spread in order over the video


def _index(img: np.ndarray) -> int:
    """The frame index that :func:`_frame` wrote into an RGB image."""
    return int(round(img[:, W // 2 :, 2].mean() / 8))


@pytest.mark.parametrize("source", ["avi", "folder"])
def test_a_clip_is_a_video_of_its_own(source, request):
    path = request.getfixturevalue(source)
    clip = Clip(path, 10, 22)
    assert probe(clip).n_frames == 12 and count_frames(clip) == 12
    frames = list(iter_frames(clip))
    assert [i for i, _ in frames] == list(range(12))
    assert [_index(img) for _, img in frames] == list(range(10, 22))
    # start / stop count from the clip's first frame and never leave it
    assert [i for i, _ in iter_frames(clip, start=3, stop=50)] == list(range(3, 12))
    assert [_index(f) for f in read_frames(clip, [11, 0])] == [21, 10]
    with pytest.raises(VideoError, match="not found"):
        read_frames(clip, [12])
    means = [m.mean() for m in sample_frames(clip, 4)]
    whole = [m.mean() for m in sample_frames(path, N)]
    assert means == sorted(means) and whole[10] <= means[0] and means[-1] <= whole[21]
    open_end = Clip(path, 25)
    assert probe(open_end).n_frames == 5 == len(list(iter_frames(open_end)))


def test_bad_clips(avi):
    with pytest.raises(VideoError, match="starts at frame 40.*30 frames"):
        probe(Clip(avi, 40, 50))
    with pytest.raises(ValueError, match="bad frame range"):
        Clip(avi, 5, 5)
    assert probe(Clip(avi, 20, 100)).n_frames == 10  # a range past the end stops at the end
    assert "frames 20:100" in str(Clip(avi, 20, 100))


def test_corrupt_file_names_last_good_frame(avi, tmp_path, caplog):
    data = avi.read_bytes()
    bad = tmp_path / "bad.avi"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        VideoError, match=r"bad\.avi: decoded only \d+ of the 30 frames.*last good frame \d+"
    ):
        list(iter_frames(bad))
    with caplog.at_level(logging.WARNING):
        good = list(iter_frames(bad, on_mismatch="warn"))
    assert 0 < len(good) < N
    assert "truncated or corrupt" in caplog.text
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00garbage" * 64)
    with pytest.raises(VideoError, match=r"junk\.mp4: cannot open video"):
        list(iter_frames(junk))
    with pytest.raises(VideoError, match="cannot open"):
        probe(junk)
    with pytest.raises(VideoError, match="does not exist"):
        probe(tmp_path / "missing.mp4")


def test_folder_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(VideoError, match="no image frames"):
        probe(tmp_path / "empty")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "0.png"), _frame(0))
    cv2.imwrite(str(mixed / "1.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(VideoError, match=r"1\.png: frame 1 is 10x10"):
        list(iter_frames(mixed))
    (mixed / "2.png").write_bytes(b"broken")
    with pytest.raises(VideoError, match=r"2\.png: cannot read"):
        list(iter_frames(mixed, start=2))


def test_prefetch_passes_items_and_errors():
    assert list(prefetch(iter(range(50)), size=3)) == list(range(50))

    def failing():
        yield 1
        raise VideoError("boom")

    it = prefetch(failing())
    assert next(it) == 1
    with pytest.raises(VideoError, match="boom"):
        next(it)
