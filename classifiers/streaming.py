"""Prediction in bounded memory: one video's feature rows in chunks, regrouped into blocks.

A classifier describes a frame by the frames around it (the 1D-conv network's window, the
boosted trees' windowed features), so a video cannot be cut anywhere and predicted piece by
piece: each piece needs the rows its windows read on either side. :func:`blocks` takes a
video's rows in chunks of any size, in order, and hands them on as blocks of a fixed number
of frames, each with up to ``context`` rows of the video on either side. Memory is then a
block, its context and a chunk, whatever the length of the video.

The blocks do not follow the chunks: they start at the video's first row and every
``size`` rows after it, as a classifier's batches over the whole video do. So a video
predicted from chunks is computed block for block exactly as the whole video is, and the
result is identical to the bit, not merely close (a batch or a sum of another extent may
round otherwise). A block's context is cut at the video's first and last rows only, so a
classifier that pads past a window's reach (zeros, a shorter window) does so at the true ends
of the video and nowhere else.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Block:
    """One block of a video's rows, with its context.

    Attributes
    ----------
    rows
        The video's rows ``lo .. hi - 1``: the block and up to ``context`` rows each side,
        fewer only where the video ends (its first or last row).
    start, stop
        The block is ``rows[start:stop]``.
    """

    rows: np.ndarray
    start: int
    stop: int


def blocks(chunks: Iterable[np.ndarray], size: int, context: int) -> Iterator[Block]:
    """The rows of one video, given in ``chunks`` (in order, any lengths), as blocks.

    Block ``i`` holds the video's rows ``i * size .. (i + 1) * size - 1`` (the last one
    possibly fewer) with ``context`` rows each side, cut at the video's ends: what a loop over
    the whole video in steps of ``size`` would slice out of it. A block is yielded as soon as
    the chunks have reached its right context (or the video's end). Its ``rows`` may be a view
    of the blocks' buffer: use it before asking for the next block.
    """
    if size < 1 or context < 0:
        raise ValueError(f"block size must be >= 1 and context >= 0, got {size}, {context}")
    buf = None  # the rows from video row ``base`` on
    base = 0
    pending: list[np.ndarray] = []  # chunks received and not yet joined to buf
    received = 0  # rows received so far
    pos = 0  # the next block's first row

    def joined() -> np.ndarray:
        parts = ([] if buf is None else [buf]) + pending
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    for chunk in chunks:
        if len(chunk) == 0:
            continue
        pending.append(chunk)
        received += len(chunk)
        if received < pos + size + context:
            continue
        buf, pending = joined(), []
        while received >= pos + size + context:
            lo = max(0, pos - context)
            yield Block(buf[lo - base : pos + size + context - base], pos - lo, pos + size - lo)
            pos += size
        drop = max(0, pos - context) - base  # rows no later block reads
        buf, base = buf[drop:], base + drop
    if not received:
        return
    buf, pending = joined(), []
    while pos < received:  # the last blocks: their right context is cut at the video's end
        stop, lo = min(pos + size, received), max(0, pos - context)
        yield Block(buf[lo - base : min(received, stop + context) - base], pos - lo, stop - lo)
        pos = stop
