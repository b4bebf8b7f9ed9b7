"""The keypoints_gt check reads a table in batches with the same verdicts as whole."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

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
