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
        batches = pq.ParquetFile(source).iter_batches(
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
            raise ValueError(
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
