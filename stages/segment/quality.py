"""Per-video mask quality: a summary table and a warning in plain words when masks look wrong.

A green run can still track the wrong things: animals that rest long enough to be part of the
background are not found, and the spot where an animal rested can be tracked as an animal
(a *ghost*) while the animal walks elsewhere. This module measures, per agent slot, how often
the agent was found, merged, uncertain or relinked, how long it stayed motionless, and how
often it stayed motionless while animal-sized foreground was seen where no agent was tracked
(what a ghost does: the real animal moves on, untracked), plus the drift of its mask area;
the words a biologist can act on are :func:`evaluation.mask_quality.quality_warning`'s.

The untracked foreground is measured during segmentation (:func:`untracked_area`), from the
blobs the detector found anyway.
"""

from __future__ import annotations

import heapq
import math

import cv2
import numpy as np
import pyarrow as pa

from evaluation.mask_quality import QUALITY_SCHEMA
from stages.segment import ABSENT, MERGED, RELINKED, UNCERTAIN
from stages.segment.background import Blob
from stages.segment.tracking.blobs import overlap

STILL_RUN_S = 2.0
"""Motionless runs shorter than this (seconds) do not count as ghost-like."""
STILL_LENGTHS = 0.05
"""Motionless: the centroid moved less than this many animal lengths over :data:`LAG_S`."""
LAG_S = 0.5
"""Time step (seconds) over which motion is measured."""
UNTRACKED_AREA = 0.5
"""Untracked foreground counts in a frame when it covers at least this share of an animal."""


def lag_frames(fps: float) -> int:
    """Frames in :data:`LAG_S` seconds at ``fps`` (at least 1)."""
    return max(1, round(LAG_S * fps))


def untracked_area(blobs: list[Blob], placed: list[tuple[int, int, int, np.ndarray]]) -> int:
    """Pixels of the foreground blobs that share no pixel with any placed agent mask.

    Parameters
    ----------
    blobs
        The frame's foreground blobs.
    placed
        The agents' masks as ``(slot, x0, y0, mask)``.
    """
    return sum(
        b.area
        for b in blobs
        if not any(overlap(b.x0, b.y0, b.mask, x0, y0, m) for _, x0, y0, m in placed)
    )


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of each run of True in a boolean array."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _area_drift(area: np.ndarray, alone: np.ndarray, part: int) -> float:
    """Largest over smallest median area of the video's parts of ``part`` frames.

    Only frames where the agent is found on its own (``alone``: not merged with another)
    count, and a part counts when a fifth of its frames (at least 3) do.
    """
    medians = []
    for s in range(0, len(area), part):
        a, ok = area[s : s + part], alone[s : s + part]
        if ok.sum() >= max(3, 0.2 * len(ok)):
            medians.append(float(np.median(a[ok])))
    if len(medians) < 2 or min(medians) <= 0:
        return 1.0
    return max(medians) / min(medians)


QUALITY_COLUMNS = ("frame", "agent", "flags", "cx", "cy", "area")
"""The columns of the tracks table that :func:`quality_table` reads."""


def quality_table(
    video_id: str,
    tracks: pa.Table,
    n_agents: int,
    fps: float,
    animal_area: float | None = None,
    untracked: np.ndarray | None = None,
) -> pa.Table:
    """The quality summary of one video (see :data:`QUALITY_SCHEMA`).

    Parameters
    ----------
    video_id
        Id written into every row.
    tracks
        The video's tracks table (:data:`stages.segment.TRACKS_SCHEMA`), frames from 0; only
        its :data:`QUALITY_COLUMNS` are read.
    n_agents
        Agent slots.
    fps
        Frame rate (sets the motion time step and the run durations).
    animal_area
        Area of one animal (pixels); ``None``: the median area of the found masks.
    untracked
        Per frame, the foreground area where no agent is tracked (:func:`untracked_area`);
        ``None`` when not measured (the ghost-like and untracked figures are then NaN).
    """
    frame = tracks.column("frame").to_numpy()
    agent = tracks.column("agent").to_numpy().astype(int)
    n_frames = int(frame.max()) + 1 if len(frame) else 0
    if n_frames == 0:
        raise ValueError(f"{video_id}: no tracks to summarise")
    shape = (n_agents, n_frames)
    flags = np.full(shape, ABSENT, np.int64)
    cx = np.full(shape, np.nan)
    cy = np.full(shape, np.nan)
    area = np.zeros(shape)
    keep = (agent >= 1) & (agent <= n_agents)
    idx = (agent[keep] - 1, frame[keep])
    flags[idx] = tracks.column("flags").to_numpy()[keep]
    cx[idx] = tracks.column("cx").to_numpy(zero_copy_only=False)[keep]
    cy[idx] = tracks.column("cy").to_numpy(zero_copy_only=False)[keep]
    area[idx] = tracks.column("area").to_numpy()[keep]
    present = (flags & ABSENT) == 0
    if animal_area is None:
        animal_area = float(np.median(area[present])) if present.any() else 1.0
    length = math.sqrt(max(animal_area, 1.0))
    lag = lag_frames(fps)
    part = max(round(fps), -(-n_frames // 10))  # tenths of the video, at least 1 s each
    unseen = None
    if untracked is not None:
        if len(untracked) != n_frames:
            raise ValueError(
                f"{video_id}: {len(untracked)} untracked-area values for {n_frames} frames"
            )
        unseen = np.asarray(untracked) >= UNTRACKED_AREA * animal_area
    nan = float("nan")
    rows = []
    for a in range(n_agents):
        moved = np.full(n_frames, np.inf)
        moved[lag:] = np.hypot(cx[a, lag:] - cx[a, :-lag], cy[a, lag:] - cy[a, :-lag])
        still = moved < STILL_LENGTHS * length  # NaN (absent) compares False
        runs = _runs(still)
        # A motionless run covers the lag window that ends at its first frame, too.
        longest = max((b - s + lag for s, b in runs), default=0)
        ghost = nan
        if unseen is not None:
            ghost_frames = sum(
                int(unseen[max(0, s - lag) : b].sum())
                for s, b in runs
                if b - s + lag >= STILL_RUN_S * fps
            )
            ghost = ghost_frames / n_frames
        rows.append(
            {
                "agent": a + 1,
                "found": float(present[a].mean()),
                "merged": float(((flags[a] & MERGED) > 0).mean()),
                "uncertain": float(((flags[a] & UNCERTAIN) > 0).mean()),
                "uncertain_runs": len(_runs((flags[a] & UNCERTAIN) > 0)),
                "relinked": float(((flags[a] & RELINKED) > 0).mean()),
                "still_s": longest / fps,
                "ghost_like": ghost,
                "untracked": nan,
                "area_drift": _area_drift(area[a], present[a] & ((flags[a] & MERGED) == 0), part),
            }
        )
    video = {
        "agent": 0,
        "found": float(present.all(axis=0).mean()),
        "merged": float(((flags & MERGED) > 0).any(axis=0).mean()),
        "uncertain": float(((flags & UNCERTAIN) > 0).any(axis=0).mean()),
        "uncertain_runs": len(_runs(((flags & UNCERTAIN) > 0).any(axis=0))),
        "relinked": float(((flags & RELINKED) > 0).any(axis=0).mean()),
        "still_s": max(r["still_s"] for r in rows),
        "ghost_like": nan if unseen is None else max(r["ghost_like"] for r in rows),
        "untracked": nan if unseen is None else float(unseen.mean()),
        "area_drift": max(r["area_drift"] for r in rows),
    }
    rows = [video, *rows]
    columns = {"video_id": [video_id] * len(rows), "frames": [n_frames] * len(rows)}
    for name in QUALITY_SCHEMA.names:
        if name not in columns:
            columns[name] = [r[name] for r in rows]
    return pa.table(columns, schema=QUALITY_SCHEMA)


class ContactSheet:
    """Frames kept during segmentation for a contact sheet: evenly spaced ones and the worst.

    A frame's badness is 3 per agent not found, 2 per uncertain identity and 1 per merged
    agent; the ``worst`` baddest frames (the first of equals) and ``regular`` evenly spaced
    ones are kept, shrunk to ``width`` pixels across, with their agents' masks, so the sheet
    costs no second pass over the video. Slots are provisional until :meth:`png` maps them.

    Parameters
    ----------
    n_frames
        Expected frames of the video (for the even spacing).
    worst, regular
        How many frames of each kind.
    width
        Width (pixels) of each tile.
    """

    def __init__(self, n_frames: int, worst: int = 6, regular: int = 4, width: int = 320):
        self.regular = {int(round(x)) for x in np.linspace(0, max(0, n_frames - 1), regular)}
        self.worst = worst
        self.width = width
        self.kept: dict[int, tuple] = {}  # frame -> (index, badness, small image, placed)
        self._bad: list[tuple[float, int]] = []  # (badness, -frame) heap of the worst kept

    @staticmethod
    def badness(flags: list[int]) -> float:
        """How bad a frame is, from its agents' flags."""
        return float(
            sum(3 * bool(f & ABSENT) + 2 * bool(f & UNCERTAIN) + bool(f & MERGED) for f in flags)
        )

    def offer(self, frame: int, index: int, gray: np.ndarray, placed: list, bad: float) -> None:
        """Keep frame ``frame`` (pass index ``index``) if it is evenly spaced or among the worst."""
        keep_regular = frame in self.regular
        keep_bad = bad > 0 and (len(self._bad) < self.worst or (bad, -frame) > self._bad[0])
        if not (keep_regular or keep_bad):
            return
        if keep_bad:
            heapq.heappush(self._bad, (bad, -frame))
            if len(self._bad) > self.worst:
                _, old = heapq.heappop(self._bad)
                if -old not in self.regular:
                    self.kept.pop(-old, None)
        if frame not in self.kept:
            self.kept[frame] = (index, bad, self._shrink(gray), list(placed))

    def _shrink(self, gray: np.ndarray) -> np.ndarray:
        h, w = gray.shape
        scale = min(1.0, self.width / w)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        return cv2.resize(gray, size, interpolation=cv2.INTER_AREA)

    def png(self, mapping: np.ndarray, height: int, width: int) -> bytes:
        """The sheet as PNG bytes: tiles in frame order, mask outlines, final ids, captions.

        Parameters
        ----------
        mapping
            (F, N) final slot (0-based) of each provisional slot per pass index.
        height, width
            The video's frame size.
        """
        tiles = []
        for frame in sorted(self.kept):
            index, bad, small, placed = self.kept[frame]
            labels = np.zeros((height, width), np.uint8)
            for slot, x0, y0, m in placed:
                final = int(mapping[index, slot - 1]) + 1
                labels[y0 : y0 + m.shape[0], x0 : x0 + m.shape[1]][m] = final
            sh, sw = small.shape
            labels = cv2.resize(labels, (sw, sh), interpolation=cv2.INTER_NEAREST)
            tile = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
            for agent in range(1, int(labels.max()) + 1):
                m = (labels == agent).astype(np.uint8)
                if not m.any():
                    continue
                color = _COLORS[(agent - 1) % len(_COLORS)]
                cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                cv2.drawContours(tile, cnts, -1, color, 1)
                ys, xs = np.nonzero(m)
                org = (int(xs.mean()) + 4, max(10, int(ys.min()) - 2))
                cv2.putText(tile, str(agent), org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1)
            caption = f"frame {frame}" + (f"  badness {bad:.0f}" if bad else "")
            cv2.rectangle(tile, (0, 0), (sw, 14), (0, 0, 0), -1)
            cv2.putText(tile, caption, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1)
            tiles.append(tile)
        if not tiles:
            raise ValueError("contact sheet: no frames were kept")
        cols = min(5, len(tiles))
        th = max(t.shape[0] for t in tiles)
        tw = max(t.shape[1] for t in tiles)
        rows = -(-len(tiles) // cols)
        sheet = np.zeros((rows * th, cols * tw, 3), np.uint8)
        for k, tile in enumerate(tiles):
            r, c = divmod(k, cols)
            sheet[r * th : r * th + tile.shape[0], c * tw : c * tw + tile.shape[1]] = tile
        ok, buf = cv2.imencode(".png", sheet)
        if not ok:
            raise ValueError("contact sheet: PNG encoding failed")
        return buf.tobytes()


_COLORS = ((80, 80, 255), (80, 220, 80), (255, 160, 80), (60, 220, 255), (255, 80, 220))
"""Outline colours (BGR) per agent id."""
