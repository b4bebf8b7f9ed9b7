"""Key-frame positions of an MP4 / QuickTime video, read from its sample table.

An ISO base media file (``.mp4``, ``.mov``, ``.m4v``) lists the sync samples (key frames) of
each track in the ``stss`` box of ``moov/trak/mdia/minf/stbl``. Knowing them lets a reader
that samples frames for statistics land a little after a key frame, where a seek costs a few
decodes instead of a whole group of pictures. Only the box headers and that one table are
read, so this takes well under a millisecond even on long files.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

ISO_SUFFIXES = (".mp4", ".mov", ".m4v")


def _boxes(f: BinaryIO, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """(type, payload start, box end) of the boxes that tile ``[start, end)``."""
    pos = start
    while pos + 8 <= end:
        f.seek(pos)
        size, kind = struct.unpack(">I4s", f.read(8))
        header = 8
        if size == 1:  # 64-bit size follows the type
            size = struct.unpack(">Q", f.read(8))[0]
            header = 16
        elif size == 0:  # the box runs to the end of its parent
            size = end - pos
        if size < header or pos + size > end:
            return  # a damaged box: stop rather than read garbage
        yield kind, pos + header, pos + size
        pos += size


def _child(f: BinaryIO, start: int, end: int, path: list[bytes]) -> tuple[int, int] | None:
    """Payload range of the first box along ``path`` under ``[start, end)``."""
    for kind, s, e in _boxes(f, start, end):
        if kind == path[0]:
            return (s, e) if len(path) == 1 else _child(f, s, e, path[1:])
    return None


def key_frames(path: str | Path) -> list[int] | None:
    """Frame indices (from 0, in sample order) of the key frames of a video's first video track.

    Parameters
    ----------
    path
        A video file. Only ``.mp4``, ``.mov`` and ``.m4v`` are parsed.

    Returns
    -------
    The sorted key-frame indices, or ``None`` when they are not known: another container, a
    file that cannot be parsed, or a track with no ``stss`` box (in which every frame is a
    key frame). Indices are in decoding order; with B-frames a key frame's display index can
    differ by a frame or two, which is why callers aim a few frames after it.
    """
    path = Path(path)
    if path.suffix.lower() not in ISO_SUFFIXES or not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            moov = _child(f, 0, os.path.getsize(path), [b"moov"])
            if moov is None:
                return None
            for kind, s, e in _boxes(f, *moov):
                if kind != b"trak":
                    continue
                hdlr = _child(f, s, e, [b"mdia", b"hdlr"])
                if hdlr is None:
                    continue
                f.seek(hdlr[0] + 8)  # version/flags (4) and pre_defined (4), then the type
                if f.read(4) != b"vide":
                    continue
                stss = _child(f, s, e, [b"mdia", b"minf", b"stbl", b"stss"])
                if stss is None:
                    return None
                f.seek(stss[0] + 4)  # skip version/flags
                (count,) = struct.unpack(">I", f.read(4))
                if count == 0 or stss[0] + 8 + 4 * count > stss[1]:
                    return None
                samples = struct.unpack(f">{count}I", f.read(4 * count))
                return sorted(n - 1 for n in samples if n >= 1)
    except (OSError, struct.error):
        return None
    return None
