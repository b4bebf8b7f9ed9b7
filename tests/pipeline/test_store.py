import os

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import store
from pipeline.store import (
    ArtifactError,
    HashCache,
    TableSpec,
    TableWriter,
    atomic_path,
    iter_tables,
    read_table,
    write_table,
)

SPEC = TableSpec(pa.schema([("video_id", pa.string()), ("frame", pa.int32())]), pa.float32())


def table(n=3, **extra):
    cols = {"video_id": ["v"] * n, "frame": pa.array(range(n), pa.int32())}
    cols.update(extra)
    return pa.table(cols)


def test_write_read_round_trip_and_casts_pandas(tmp_path):
    df = table(4).to_pandas()
    df["speed"] = [1.0, 2.0, 3.0, 4.0]  # float64 in pandas -> cast to the declared float32
    path = write_table(tmp_path / "x.parquet", df, SPEC)
    t = read_table(path, SPEC)
    assert t.schema.field("speed").type == pa.float32()
    assert t.num_rows == 4


def test_schema_errors_name_file_and_column(tmp_path):
    with pytest.raises(ArtifactError, match=r"x.parquet: missing column 'frame'"):
        write_table(tmp_path / "x.parquet", pa.table({"video_id": ["v"]}), SPEC)
    bad = pa.table({"video_id": ["v"], "frame": pa.array(["not an int"])})
    with pytest.raises(ArtifactError, match=r"column 'frame' has type string, expected int32"):
        write_table(tmp_path / "x.parquet", bad, SPEC)
    strict = TableSpec(SPEC.schema)
    with pytest.raises(ArtifactError, match="unexpected column 'other'"):
        write_table(
            tmp_path / "x.parquet", table(other=pa.array([1.0, 2, 3], pa.float32())), strict
        )
    assert not (tmp_path / "x.parquet").exists()
    # a file written by someone else with a wrong dtype is caught on read, too
    pq.write_table(
        pa.table({"video_id": ["v"], "frame": pa.array([1], pa.int64())}), tmp_path / "y.parquet"
    )
    with pytest.raises(ArtifactError, match=r"y.parquet: column 'frame' has type int64"):
        read_table(tmp_path / "y.parquet", SPEC)


def test_truncated_and_corrupt_files_are_reported_with_path(tmp_path):
    path = write_table(tmp_path / "x.parquet", table(100), SPEC)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match=f"{path}: not a readable Parquet file"):
        read_table(path, SPEC)
    path.write_bytes(b"garbage" * 10)
    with pytest.raises(ArtifactError, match="not a readable Parquet file"):
        read_table(path, SPEC)
    with pytest.raises(ArtifactError, match="does not exist"):
        read_table(tmp_path / "missing.parquet", SPEC)


def test_atomic_path_keeps_old_content_on_error(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["f.txt"]


def test_table_writer_streams_row_groups_and_is_atomic(tmp_path):
    path = tmp_path / "s.parquet"
    write_table(path, table(1), SPEC)
    with pytest.raises(RuntimeError):
        with TableWriter(path, SPEC) as w:
            w.write(table(2))
            raise RuntimeError("interrupted")
    assert read_table(path, SPEC).num_rows == 1
    with TableWriter(path, SPEC) as w:
        for _ in range(3):
            w.write(table(2))
    assert pq.ParquetFile(path).metadata.num_row_groups == 1  # small batches are gathered
    assert read_table(path, SPEC).num_rows == 6
    with TableWriter(path, SPEC, row_group_rows=4) as w:
        for _ in range(5):
            w.write(table(2))
    assert [pq.ParquetFile(path).metadata.row_group(i).num_rows for i in range(3)] == [4, 4, 2]
    assert read_table(path, SPEC).column("frame").to_pylist() == [0, 1] * 5
    with TableWriter(path, SPEC, row_group_bytes=1) as w:  # the byte cap: one group a batch
        for _ in range(3):
            w.write(table(2))
    assert pq.ParquetFile(path).metadata.num_row_groups == 3


def test_iter_tables_reads_in_batches_and_checks_first(tmp_path):
    path = write_table(
        tmp_path / "x.parquet", table(10, speed=pa.array(range(10), pa.float32())), SPEC
    )
    parts = list(iter_tables(path, SPEC, batch_rows=4))
    assert [t.num_rows for t in parts] == [4, 4, 2]
    assert pa.concat_tables(parts).equals(read_table(path, SPEC))
    (only,) = iter_tables(path, SPEC, columns=["frame"])
    assert only.column_names == ["frame"]
    # errors come when called, before any batch, and name the file and column
    with pytest.raises(ArtifactError, match=r"x.parquet: missing column 'nope'"):
        iter_tables(path, SPEC, columns=["nope"])
    with pytest.raises(ArtifactError, match=r"x.parquet: unexpected column 'speed'"):
        iter_tables(path, TableSpec(SPEC.schema))
    with pytest.raises(ArtifactError, match="does not exist"):
        iter_tables(tmp_path / "missing.parquet", SPEC)
    path.write_bytes(b"garbage" * 10)
    with pytest.raises(ArtifactError, match="not a readable Parquet file"):
        iter_tables(path, SPEC)


def test_hash_cache_fast_path_and_change(tmp_path):
    f = tmp_path / "video.bin"
    f.write_bytes(b"a" * 1000)
    cache = HashCache(tmp_path / "cache.json")
    h1 = cache.hash(f)
    cache.save()
    again = HashCache(tmp_path / "cache.json")
    assert again.hash(f) == h1 and not again._dirty  # served from size + mtime
    f.write_bytes(b"b" * 1000)
    os.utime(f, ns=(1, 1))
    assert HashCache(tmp_path / "cache.json").hash(f) != h1


def test_write_table_splits_a_large_table_into_row_groups(tmp_path, monkeypatch):
    """A whole table is written in row groups too, so a streaming reader decodes one at a time."""
    path = tmp_path / "t.parquet"
    monkeypatch.setattr(store, "ROW_GROUP_ROWS", 4)
    write_table(path, table(10), SPEC)
    meta = pq.ParquetFile(path).metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [4, 4, 2]
    monkeypatch.setattr(store, "ROW_GROUP_ROWS", 65_536)
    monkeypatch.setattr(store, "ROW_GROUP_BYTES", 1)  # the byte cap: one row a group
    write_table(path, table(3), SPEC)
    assert pq.ParquetFile(path).metadata.num_row_groups == 3
    assert read_table(path, SPEC).column("frame").to_pylist() == [0, 1, 2]
