"""A video's rows in chunks regrouped into blocks with context (classifiers/streaming.py)."""

import numpy as np
import pytest

from classifiers.streaming import blocks


def _whole(x: np.ndarray, size: int, context: int):
    """The blocks a loop over the whole video in steps of ``size`` slices out of it."""
    n = len(x)
    for s in range(0, n, size):
        e = min(s + size, n)
        lo, hi = max(0, s - context), min(n, e + context)
        yield x[lo:hi], s - lo, e - lo


def test_blocks_are_the_slices_of_the_whole_video_whatever_the_chunks():
    rng = np.random.default_rng(0)
    for _ in range(500):
        n, size, context = (int(v) for v in rng.integers([0, 1, 0], [80, 20, 15]))
        x = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
        cuts = np.sort(rng.integers(0, n + 1, size=int(rng.integers(0, 10))))
        got = [(b.rows, b.start, b.stop) for b in blocks(np.split(x, cuts), size, context)]
        expected = list(_whole(x, size, context))
        assert len(got) == len(expected), (n, size, context, cuts)
        for (rows, start, stop), (rows_e, start_e, stop_e) in zip(got, expected, strict=True):
            np.testing.assert_array_equal(rows, rows_e)
            assert (start, stop) == (start_e, stop_e)


def test_context_is_cut_at_the_video_ends_only():
    x = np.arange(20, dtype=np.float32)[:, None]
    out = list(blocks([x[:7], x[7:9], x[9:]], 5, 3))
    assert [(b.rows[0, 0], b.rows[-1, 0], b.start, b.stop) for b in out] == [
        (0, 7, 0, 5),  # the first frame: no rows before it
        (2, 12, 3, 8),
        (7, 17, 3, 8),
        (12, 19, 3, 8),  # the last frame: no rows after it
    ]


def test_a_block_comes_as_soon_as_its_context_is_read():
    read = []

    def chunks():
        for i in range(1000):  # one row at a time, far more than the blocks need
            read.append(i)
            yield np.full((1, 1), i, np.float32)

    stream = blocks(chunks(), 4, 2)
    first = next(stream)
    assert len(read) == 6  # the block's 4 rows and 2 rows of context after it
    second = next(stream)
    assert len(read) == 10
    assert second.rows[:, 0].tolist() == list(range(2, 10))
    assert first.stop == 4


def test_bad_block_arguments():
    with pytest.raises(ValueError, match="block size"):
        list(blocks([np.zeros((3, 1))], 0, 1))
    with pytest.raises(ValueError, match="context"):
        list(blocks([np.zeros((3, 1))], 2, -1))
    assert list(blocks([], 4, 2)) == [] == list(blocks([np.zeros((0, 3))], 4, 2))
