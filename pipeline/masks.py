"""Agent label maps: lossless PNG encoding, and reading the masks contract.

A label map is an (H, W) integer image: 0 is background and n is agent slot n.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.errors import BkindError

MASKS_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("frame", pa.int32()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("labels_png", pa.binary()),
    ]
)


def encode_label_map(labels: np.ndarray) -> bytes:
    """Encode an (H, W) label map as a lossless PNG (uint8, or uint16 above 255 agents)."""
    import cv2

    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"label map must be 2-D, got shape {labels.shape}")
    dtype = np.uint8 if labels.max(initial=0) < 256 else np.uint16
    ok, buf = cv2.imencode(".png", labels.astype(dtype))
    if not ok:
        raise ValueError("could not encode label map as PNG")
    return buf.tobytes()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_ADLER_MOD = 65521


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))
    )


class SparseLabelPng:
    """Lossless 8-bit grayscale PNG encoder for label maps that are zero outside a few bands.

    A label map of placed masks is zero in every row that no mask reaches, and deflating a
    megapixel of mostly zeros costs as much as decoding the video frame. Only the row bands
    that masks cover are painted and compressed; runs of zero rows are pre-compressed
    segments (one per power of two of rows, made once), joined by full flushes, which is a
    valid zlib stream; the Adler-32 of a zero run follows from the running sums. Decodes like
    any PNG (:func:`decode_label_map`); :func:`encode_label_map` is the general encoder.
    """

    def __init__(self, height: int, width: int, level: int = 1):
        self.height, self.width, self.level = height, width, level
        self._ihdr = _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
        self._iend = _png_chunk(b"IEND", b"")
        self._zero_rows: dict[int, bytes] = {}

    def _deflate(self, raw) -> bytes:
        c = zlib.compressobj(self.level, zlib.DEFLATED, -15)
        return c.compress(raw) + c.flush(zlib.Z_FULL_FLUSH)

    def _zeros(self, rows: int, pieces: list[bytes]) -> None:
        bit = 1
        while rows:
            if rows & bit:
                seg = self._zero_rows.get(bit)
                if seg is None:
                    seg = self._zero_rows[bit] = self._deflate(bytes(bit * (self.width + 1)))
                pieces.append(seg)
                rows ^= bit
            bit <<= 1

    def encode(self, placed: list[tuple[int, int, int, np.ndarray]]) -> bytes:
        """PNG of the label map in which each ``(value, x0, y0, mask)`` sets its mask's pixels.

        Masks are painted in the given order (a later one wins where they overlap); values
        must be below 256.
        """
        w = self.width
        spans: list[list[int]] = []
        for y0, y1 in sorted((int(p[2]), int(p[2]) + p[3].shape[0]) for p in placed):
            if spans and y0 <= spans[-1][1]:
                spans[-1][1] = max(spans[-1][1], y1)
            else:
                spans.append([y0, y1])
        pieces: list[bytes] = []
        a, b, y = 1, 0, 0
        for s0, s1 in spans:
            self._zeros(s0 - y, pieces)
            b = (b + (s0 - y) * (w + 1) * a) % _ADLER_MOD
            band = np.zeros((s1 - s0, w + 1), np.uint8)  # column 0: the row's filter byte
            for value, x0, y0, mask in placed:
                if s0 <= y0 < s1:
                    h, mw = mask.shape
                    band[y0 - s0 : y0 - s0 + h, 1 + x0 : 1 + x0 + mw][mask] = value
            raw = band.data
            pieces.append(self._deflate(raw))
            adler = zlib.adler32(raw, (b << 16) | a)
            a, b, y = adler & 0xFFFF, adler >> 16, s1
        self._zeros(self.height - y, pieces)
        b = (b + (self.height - y) * (w + 1) * a) % _ADLER_MOD
        pieces.append(b"\x03\x00")  # an empty final block
        idat = b"\x78\x01" + b"".join(pieces) + struct.pack(">I", (b << 16) | a)
        return _PNG_SIGNATURE + self._ihdr + _png_chunk(b"IDAT", idat) + self._iend


def decode_label_map(data: bytes) -> np.ndarray:
    """Decode a PNG label map back to an (H, W) integer array."""
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None or arr.ndim != 2:
        raise ValueError("not a single-channel PNG label map")
    return arr


def iter_masks(source: str | Path | pa.Table) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame, label_map)`` from a masks Parquet file or table, in frame order.

    A file is read one row group at a time, so memory stays bounded for long videos.
    """
    import pyarrow.parquet as pq

    if isinstance(source, pa.Table):
        batches = source.to_batches()
    else:
        batches = pq.ParquetFile(source, pre_buffer=False).iter_batches(
            columns=["frame", "labels_png"], batch_size=256
        )
    for batch in batches:
        frames = batch.column("frame").to_pylist()
        pngs = batch.column("labels_png").to_pylist()
        for f, png in zip(frames, pngs, strict=True):
            yield int(f), decode_label_map(png)


def masks_table(video_id: str, frames: list[int], label_maps: list[np.ndarray]) -> pa.Table:
    """Rows of the masks contract for a batch of frames.

    Parameters
    ----------
    video_id
        The video's id.
    frames
        Frame indices, one per label map.
    label_maps
        (H, W) integer label maps (0 background, n agent slot n).
    """
    if len(frames) != len(label_maps):
        raise ValueError(f"masks_table: {len(frames)} frames but {len(label_maps)} label maps")
    return pa.table(
        {
            "video_id": pa.array([video_id] * len(frames), pa.string()),
            "frame": pa.array(frames, pa.int32()),
            "height": pa.array([m.shape[0] for m in label_maps], pa.int32()),
            "width": pa.array([m.shape[1] for m in label_maps], pa.int32()),
            "labels_png": pa.array([encode_label_map(m) for m in label_maps], pa.binary()),
        },
        schema=MASKS_SCHEMA,
    )


def read_masks(source: str | Path | pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """All label maps of a masks file or table as ``(frames, maps)``: (F,) and (F, H, W).

    Loads everything into memory: for short videos and tests. Use :func:`iter_masks` to
    stream long ones.

    Raises
    ------
    ValueError
        When the label maps do not all have the same size (naming the frame).
    """
    frames, maps = [], []
    for f, m in iter_masks(source):
        if maps and m.shape != maps[0].shape:
            raise BkindError(
                f"{source if not isinstance(source, pa.Table) else 'masks table'}: frame {f} "
                f"label map is {m.shape[1]}x{m.shape[0]}, frame {frames[0]} is "
                f"{maps[0].shape[1]}x{maps[0].shape[0]}"
            )
        frames.append(f)
        maps.append(m)
    if not maps:
        return np.zeros(0, np.int64), np.zeros((0, 0, 0), np.uint8)
    return np.asarray(frames), np.stack(maps)


def relabel(labels: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    """Apply ``{old: new}`` to a label map (labels not in ``mapping`` become 0, 0 stays 0)."""
    top = max(int(labels.max(initial=0)), max(mapping, default=0))
    lut = np.zeros(top + 1, dtype=np.uint16 if max(mapping.values(), default=0) > 255 else np.uint8)
    for old, new in mapping.items():
        if old > 0:
            lut[old] = new
    return lut[labels]
