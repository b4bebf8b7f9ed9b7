"""Tables of an hour-long video read a window of frames at a time (bounded memory).

The evaluate stage scores per-frame tables (ground-truth keypoints, segment tracks, heatmaps)
that can hold millions of rows. :class:`FrameStream` takes the batches of such a table, as
:func:`pipeline.store.iter_tables` reads them, and hands out every row of the frames below a
bound, so that several tables of one video can be walked side by side, window after window,
each window holding all rows of its frames. A table whose rows are not in frame order (an
imported file) is sorted first, stably (rows of one frame keep their file order), which holds
that table in memory: the stage outputs and ``bkind synth``/``bkind import`` write frame order.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

logger = logging.getLogger(__name__)

FRAME_CHUNK = 4096
"""Frames per window of the evaluate stage's streamed passes: a few MB of rows per table."""


class FrameOrder:
    """Whether batches of rows arrive in non-decreasing frame order (fed one batch at a time)."""

    def __init__(self) -> None:
        self.ordered = True
        self._last: int | None = None

    def add(self, frames: np.ndarray) -> None:
        """Note the ``frame`` column of the next batch."""
        if len(frames) == 0:
            return
        if (self._last is not None and frames[0] < self._last) or np.any(np.diff(frames) < 0):
            self.ordered = False
        self._last = int(frames[-1])


class FrameStream:
    """Rows of one table in frame order, taken by frame bound (:meth:`take`).

    Parameters
    ----------
    batches
        Called (once) for the table's batches (pyarrow Tables with a ``frame`` column).
    schema
        Schema of the batches (for an empty window).
    ordered
        Whether the batches are in frame order (e.g. from a first pass with
        :class:`FrameOrder`); if not, they are read whole and sorted.
    what
        Name of the table in the log message about sorting.
    """

    def __init__(
        self,
        batches: Callable[[], Iterable[pa.Table]],
        schema: pa.Schema,
        ordered: bool = True,
        what: str = "table",
    ):
        self._schema = schema
        if ordered:
            self._batches: Iterator[pa.Table] = iter(batches())
        else:
            logger.info("%s: rows are not in frame order: sorting them in memory", what)
            whole = pa.concat_tables(list(batches()))
            # sort_indices is stable: rows of one frame keep their order.
            whole = whole.take(pc.sort_indices(whole, [("frame", "ascending")]))
            self._batches = iter([whole])
        self._head: pa.Table | None = None

    def _fill(self) -> bool:
        while self._head is None or self._head.num_rows == 0:
            self._head = next(self._batches, None)
            if self._head is None:
                return False
        return True

    def next_frame(self) -> int | None:
        """The first frame not yet taken (None at the end of the table)."""
        return int(self._head.column("frame")[0].as_py()) if self._fill() else None

    def take(self, stop: int) -> pd.DataFrame:
        """Every row not yet taken whose frame is below ``stop``, in order, as a DataFrame."""
        pieces = []
        while self._fill():
            frames = self._head.column("frame").to_numpy()
            k = int(np.searchsorted(frames, stop, side="left"))
            pieces.append(self._head.slice(0, k))
            self._head = self._head.slice(k)
            if k < len(frames):
                break
        if not pieces:
            return self._schema.empty_table().to_pandas()
        return pa.concat_tables(pieces).to_pandas()


def windows(streams: list[FrameStream], chunk: int = FRAME_CHUNK) -> Iterator[list[pd.DataFrame]]:
    """The rows of ``streams`` side by side, ``chunk`` frames at a time, until all are read.

    Each window starts at the smallest frame any stream still has and holds every stream's
    rows of frames below its start + ``chunk`` (an empty frame where a stream has none).
    """
    while True:
        starts = [f for f in (s.next_frame() for s in streams) if f is not None]
        if not starts:
            return
        stop = min(starts) + chunk
        yield [s.take(stop) for s in streams]
