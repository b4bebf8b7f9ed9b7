"""Label-map PNG encoding and the masks contract."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.masks import (
    MASKS_SCHEMA,
    SparseLabelPng,
    decode_label_map,
    encode_label_map,
    iter_masks,
    masks_table,
    read_masks,
    relabel,
)


def test_round_trip_uint8_and_uint16():
    rng = np.random.default_rng(0)
    small = rng.integers(0, 5, (30, 40))
    assert (decode_label_map(encode_label_map(small)) == small).all()
    assert decode_label_map(encode_label_map(small)).dtype == np.uint8
    big = rng.integers(0, 700, (30, 40))
    out = decode_label_map(encode_label_map(big))
    assert out.dtype == np.uint16 and (out == big).all()
    with pytest.raises(ValueError, match="2-D"):
        encode_label_map(np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="single-channel"):
        decode_label_map(b"not a png")


def test_table_file_and_streaming(tmp_path):
    maps = [np.full((6, 8), i % 3, np.uint8) for i in range(600)]
    table = masks_table("v", list(range(600)), maps)
    assert table.schema.equals(MASKS_SCHEMA)
    path = tmp_path / "m.parquet"
    pq.write_table(table, path, row_group_size=100)
    frames, arr = read_masks(path)
    assert (frames == np.arange(600)).all() and arr.shape == (600, 6, 8)
    assert all((m == maps[f]).all() for f, m in iter_masks(table))
    with pytest.raises(ValueError, match="2 frames but 1"):
        masks_table("v", [0, 1], maps[:1])


def test_read_masks_rejects_mixed_sizes():
    table = masks_table("v", [0, 1], [np.zeros((4, 4), np.uint8), np.zeros((5, 4), np.uint8)])
    with pytest.raises(ValueError, match="frame 1 label map is 4x5"):
        read_masks(table)


def test_relabel():
    lab = np.array([[0, 1, 2], [2, 1, 3]])
    assert (relabel(lab, {1: 2, 2: 1}) == [[0, 2, 1], [1, 2, 0]]).all()


def test_sparse_label_png_decodes_to_the_painted_label_map():
    rng = np.random.default_rng(3)
    for h, w in [(1, 1), (37, 53), (130, 64)]:
        enc = SparseLabelPng(h, w)
        assert (decode_label_map(enc.encode([])) == 0).all()
        for _ in range(20):
            ref = np.zeros((h, w), np.uint8)
            placed = []
            for value in range(1, int(rng.integers(1, 5)) + 1):
                mh, mw = int(rng.integers(1, h + 1)), int(rng.integers(1, w + 1))
                y0, x0 = int(rng.integers(0, h - mh + 1)), int(rng.integers(0, w - mw + 1))
                mask = rng.random((mh, mw)) < 0.6
                placed.append((value, x0, y0, mask))
                ref[y0 : y0 + mh, x0 : x0 + mw][mask] = value  # later masks win overlaps
            out = decode_label_map(enc.encode(placed))
            assert out.shape == (h, w) and np.array_equal(out, ref)
