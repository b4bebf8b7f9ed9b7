"""The labels and masks_gt checks read a file in batches with the verdicts of the whole table."""

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pipeline.inputs as inputs
import pipeline.labels as labels
from pipeline.input_tables import InputError, iter_input
from pipeline.video import VideoInfo

INFO = VideoInfo(path="v.mp4", n_frames=20, fps=30.0, width=64, height=48)


def outcome(check):
    try:
        return ("ok", check())
    except InputError as exc:
        return ("error", str(exc))


def labels_verdicts(table, path, rows, monkeypatch):
    """The check's outcome on the table whole (one batch), then on it and on its file in
    batches of ``rows``."""
    pq.write_table(table, path, row_group_size=rows)
    out = []
    for batch in (1_000, rows):
        monkeypatch.setattr(labels, "CHECK_ROWS", batch)
        out.append(outcome(lambda: labels.check_labels(table, path, "v", INFO)))
    file = iter_input(path, "labels", None, rows)
    out.append(outcome(lambda: labels.check_labels(file, path, "v", INFO)))
    return out


def frames(values, kind=None):
    return pa.array(values, kind or pa.int32())


@pytest.mark.parametrize("rows", [3, 7])
def test_labels_in_batches(tmp_path, monkeypatch, rows):
    n = 20
    good = list(range(n))

    def table(frame=None, behavior=None, video=None):
        return pa.table(
            {
                "video_id": video or ["v"] * n,
                "frame": frames(good) if frame is None else frame,
                "behavior": behavior or ["a"] * n,
            }
        )

    empty = [None if i in (2, 11, 19) else f for i, f in enumerate(good)]
    half = [f + (0.5 if i in (9, 15) else 0) for i, f in enumerate(good)]
    cases = {
        "good": (table(), ("ok", [])),
        "past": (table(frames([*good[:-1], 20])), "reach frame 20, but the video has 20 frames"),
        "far": (table(frames([*good[:-1], 99])), "(another video's or the whole file's"),
        "negative": (table(frames([*good[:-1], -1])), "of video 'v' has negative frame -1"),
        "empty frames": (table(frames(empty)), "column 'frame' has 3 empty value(s)"),
        "fractions": (table(frames(half, pa.float64())), "non-integer value np.float64(9.5)"),
        # an empty behaviour in the first batch, an empty frame in the last: the frame first
        "empty both": (
            table(frames([*good[:-1], None]), ["a", None, *["a"] * (n - 2)]),
            "column 'frame' has 1 empty value(s)",
        ),
        "text": (table(pa.array([None] * 9 + ["x"] * 11)), "holds text values (e.g. 'x')"),
        "other video": (table(video=["w"] * 8 + ["v"] * 12), ("ok", [])),
        "no rows": (table(video=["w"] * n), "has no rows for video 'v' (file has ['w'])"),
    }
    for name, (t, expected) in cases.items():
        whole, *batched = labels_verdicts(t, tmp_path / "labels.parquet", rows, monkeypatch)
        assert batched == [whole, whole], name
        assert whole == expected if isinstance(expected, tuple) else expected in str(whole), name


@pytest.mark.parametrize("rows", [3, 7])
def test_masks_in_batches(tmp_path, monkeypatch, rows):
    n = 20

    def verdicts(frame=None, height=None, width=None):
        table = pa.table(
            {
                "video_id": ["v"] * n,
                "frame": frames(range(n)) if frame is None else frame,
                "height": height or frames([48] * n),
                "width": width or frames([64] * n),
                "labels_png": pa.array([b""] * n, pa.binary()),
            }
        )
        path = tmp_path / "masks.parquet"
        pq.write_table(table, path, row_group_size=rows)
        out = []
        for batch in (1_000, rows):
            monkeypatch.setattr(inputs, "CHECK_ROWS", batch)
            out.append(outcome(lambda: inputs.check_masks(path, "v", INFO)))
        assert out[0] == out[1]
        return out[0]

    twice = frames([*range(10), 15, 12, *range(12, n)])  # 15 and 12 twice: 12 named
    assert "has frame 12 twice" in verdicts(twice)[1]
    small = frames([48] * 16 + [40] * 4)
    assert "frame 16 is 64x40, the video is 64x48" in verdicts(height=small)[1]
    # a frame of another size in the first batch, an empty height in a later one: the height
    wide, empty = frames([80] + [64] * (n - 1)), frames([48] * (n - 1) + [None])
    assert "column 'height' has 1 empty value(s)" in verdicts(height=empty, width=wide)[1]
    # a repeated frame in the last batch comes before a text width column
    text = pa.array(["64"] * n)
    assert "has frame 0 twice" in verdicts(frames([*range(n - 1), 0]), width=text)[1]
    assert verdicts() == ("ok", [])
