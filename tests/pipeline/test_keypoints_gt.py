"""The keypoints_gt check reads a table in batches with the same verdicts as whole."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pipeline.input_tables as input_tables
import pipeline.keypoints_gt as kgt
from pipeline.input_tables import InputError, iter_input
from pipeline.video import VideoInfo

INFO = VideoInfo(path="v.mp4", n_frames=50, fps=30.0, width=64, height=48)


def points(n_frames=50, agents=(1, 2), parts=("head", "tail"), video="v"):
    rows = [(f, a, k) for f in range(n_frames) for a in agents for k in parts]
    rng = np.random.default_rng(0)
    return pa.table(
        {
            "video_id": [video] * len(rows),
            "frame": pa.array([r[0] for r in rows], pa.int32()),
            "agent": pa.array([r[1] for r in rows], pa.int16()),
            "keypoint": [r[2] for r in rows],
            "x": pa.array(rng.uniform(0, 64, len(rows)), pa.float32()),
            "y": pa.array(rng.uniform(0, 48, len(rows)), pa.float32()),
            "visible": [True] * len(rows),
        }
    )


def verdict(table, tmp_path, rows):
    """(warnings or the error's text) of the check on the table whole and on its file in batches."""
    path = tmp_path / "kp.parquet"
    pq.write_table(table, path, row_group_size=rows)
    out = []
    for source in (table, iter_input(path, "keypoints_gt", batch_rows=rows)):
        try:
            out.append(("ok", kgt.check_keypoints(source, path, "v", INFO)))
        except InputError as exc:
            out.append(("error", str(exc)))
    return out


def with_column(table, name, values):
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))


@pytest.mark.parametrize("rows", [7, 50, 100_000])
def test_batches_and_whole_table_agree(tmp_path, monkeypatch, rows):
    monkeypatch.setattr(kgt, "CHECK_ROWS", rows)
    good = points()
    n = good.num_rows
    x = good.column("x").to_numpy().copy()
    x[n - 3] = 64.5 + 3  # 3.5 px outside: a warning
    frame = good.column("frame").to_numpy().copy()
    frame[-4:] = 50  # one frame past the end: a warning
    repeat = good.column("keypoint").to_pylist()
    repeat[n - 1] = repeat[n - 2]  # the last row repeats the one before it
    far = x.copy()
    far[5] = 200.0  # far outside: an error
    other = pa.concat_tables([points(video="w").slice(0, 11), good])  # another video's rows first
    cases = {
        "good": good,
        "near": with_column(good, "x", x),
        "past": with_column(good, "frame", frame),
        "repeat": with_column(good, "keypoint", repeat),
        "far": with_column(good, "x", far),
        "other": other,
        "none": points(video="w"),
    }
    got = {name: verdict(t, tmp_path, rows) for name, t in cases.items()}
    for name, (whole, batched) in got.items():
        assert whole == batched, name
    assert got["good"][0] == ("ok", [])
    assert "1 visible point(s) lie outside the 64x48 frame (e.g. x=67.5" in got["near"][0][1][0]
    assert "reach frame 50, but the video has 50 frames" in got["past"][0][1][0]
    assert got["repeat"][0][0] == "error"
    assert "has 1 repeated row(s), e.g. frame 49, agent 2, keypoint 'head'" in got["repeat"][0][1]
    assert "coordinates of another video" in got["far"][0][1]
    assert got["other"][0] == ("ok", [])
    assert "has no rows for video 'v' (file has ['w'])" in got["none"][0][1]


def test_empty_agent_values_are_one_value_of_their_own(tmp_path):
    table = points(n_frames=3)
    empty = [None] * table.num_rows
    for agents in (empty, [None, 1] * (table.num_rows // 2)):  # rows then repeat (frame, part)
        (whole, batched) = verdict(with_column(table, "agent", agents), tmp_path, 5)
        assert whole == batched
        assert whole[0] == "error" and "repeated row(s), e.g. frame 0, agent None" in whole[1]


def test_an_empty_file_is_checked_for_its_columns(tmp_path):
    empty = points().slice(0, 0)
    assert verdict(empty, tmp_path, 5) == [("ok", []), ("ok", [])]
    (whole, batched) = verdict(empty.drop_columns(["x"]), tmp_path, 5)
    assert whole == batched and whole[0] == "error" and "has no column 'x'" in whole[1]


def repeats_message(table):
    """The repeated-row error a whole-table check gives: every row whose (frame, agent,
    keypoint) an earlier row has, counted, and the first of them in file order named."""
    seen, count, first = set(), 0, None
    rows = zip(*(table.column(c).to_pylist() for c in ("frame", "agent", "keypoint")), strict=True)
    for frame, agent, part in rows:
        key = (frame, str(agent), str(part))
        if key in seen:
            count += 1
            first = first or key
        seen.add(key)
    frame, agent, part = first
    return f"has {count} repeated row(s), e.g. frame {frame}, agent {agent}, keypoint {part!r}"


def take(table, rows):
    return table.take(pa.array(rows))


@pytest.mark.parametrize("rows", [3, 7, 1000])
def test_repeated_rows_in_any_order_and_across_batches(tmp_path, monkeypatch, rows):
    monkeypatch.setattr(kgt, "CHECK_ROWS", rows)
    good = points(n_frames=10)  # 40 rows, 4 a frame
    n = good.num_rows
    cases = {
        # frame-ordered; row 7 (the first of the 7-row batches' second batch) repeats row 6
        "boundary": take(good, [*range(7), 6, *range(8, n)]),
        # the order breaks after frame 5: frames 2..3 again (8 repeats), and row 3 repeats row 1
        "break": take(good, [0, 1, 2, 1, *range(4, 24), *range(8, 16), *range(24, n)]),
        "unsorted": take(good, list(np.random.default_rng(1).permutation([*range(n), 5, 17, 5]))),
        # frames off the video (the keys path), and more agent x keypoint pairs than the bitmap
        "negative": with_column(take(good, [*range(n), 0]), "frame", [-1] * (n + 1)),
        "pairs": points(n_frames=2, agents=range(1, 11), parts=[f"p{i}" for i in range(8)]),
    }
    pairs = cases["pairs"]
    cases["pairs"] = take(pairs, [*range(pairs.num_rows), 3, pairs.num_rows - 1])
    monkeypatch.setattr(input_tables, "GRID_PAIRS", 32)  # the "pairs" case has 80
    for name, table in cases.items():
        (whole, batched) = verdict(table, tmp_path, rows)
        assert whole == batched, name
        assert whole[0] == "error" and whole[1].endswith(repeats_message(table)), name
    assert repeats_message(cases["boundary"]).startswith("has 1 repeated row(s), e.g. frame 1,")
    assert repeats_message(cases["break"]).startswith("has 9 repeated row(s), e.g. frame 0,")


@pytest.mark.parametrize("rows", [3, 7, 1000])
def test_a_column_problem_is_the_whole_columns(tmp_path, monkeypatch, rows):
    """Empty frame numbers are counted over every batch, and come before a text x column
    whichever batch they are in, as when the table is checked whole."""
    monkeypatch.setattr(kgt, "CHECK_ROWS", rows)
    good = points(n_frames=10)
    frames = good.column("frame").to_pylist()
    frames[1] = frames[20] = frames[39] = None
    empty = with_column(good, "frame", frames)
    text = pa.array([str(v) for v in good.column("x").to_pylist()])
    text_x = empty.set_column(empty.schema.get_field_index("x"), "x", text)
    error = (
        "error",
        f"{tmp_path / 'kp.parquet'}: keypoints_gt column 'frame' has 3 empty value(s)",
    )
    for table in (empty, text_x):
        assert verdict(table, tmp_path, rows) == [error, error]
