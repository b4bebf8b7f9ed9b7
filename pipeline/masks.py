"""Agent label maps: lossless PNG encoding, and reading the masks contract.

A label map is an (H, W) integer image: 0 is background and n is agent slot n.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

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
        batches = pq.ParquetFile(source).iter_batches(columns=["frame", "labels_png"], batch_size=256)
    for batch in batches:
        frames = batch.column("frame").to_pylist()
        pngs = batch.column("labels_png").to_pylist()
        for f, png in zip(frames, pngs, strict=True):
            yield int(f), decode_label_map(png)
