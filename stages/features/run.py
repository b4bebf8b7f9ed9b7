"""The ``features`` stage function: read keypoints and tracks, compute, write one table.

The video is worked in chunks of :data:`CHUNK_FRAMES` frames (see
:class:`stages.features.compute.ChunkedFeatures`), so memory does not grow with its length:
the heatmaps and tracks tables are read in batches, in frame order, and the features are
written as each chunk is done (:class:`pipeline.store.TableWriter` gathers them into row
groups). Both tables are written in frame order by the stages that make
them; a table that is not (written by hand, say) is read whole instead, with a warning, and
gives the same features. The ground-truth keypoints (``source: gt``) are read whole.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.keypoints_gt import KeypointsGTError, read_keypoints_gt
from pipeline.stage import StageContext
from pipeline.store import ArtifactError
from pipeline.video import probe
from stages.features.compute import Chunk, ChunkedFeatures, KeypointSeries, TrackSeries, kp_label

log = logging.getLogger(__name__)

CHUNK_FRAMES = 1024
"""Frames of features computed and written at a time (the output does not depend on it).

Its working set (the features in float64, their table, and the writer's gathered rows) is
what the stage's memory grows by up to the first full chunk: on an hour of video
(benchmarks/long_video.py's, 431 features) the stage peaked at 234 MB with 4,096 frames,
217 MB with 2,048, 212 MB with 1,024, at 5.3, 5.5 and 6.5 s (2026-12-18); with the packages
of 2026-12-25, 276 MB with 2,048 and 268 MB with 1,024 or 512, against 229 / 227 MB on its
3,000 frames. What grows with the video beside it is the Parquet writer's metadata, about
0.9 KB per column chunk until the file is closed (27 row groups of 433 columns: 10 MB)."""

BATCH_ROWS = 65_536
"""Rows of the heatmaps and tracks tables read at a time."""

KEYPOINT_VALUES = ("x", "y", "confidence", "var_x", "var_y", "cov_xy")
TRACK_VALUES = ("cx", "cy", "area", "angle", "major", "minor")


def video_frames(masks_path: Path) -> int:
    """Number of frames of a video, from the segment stage's masks (one row per frame).

    Only the ``frame`` column is read, so the label maps are not decoded. The frames must be
    0..T-1, each once.
    """
    if not masks_path.is_file():
        raise ArtifactError(f"{masks_path}: artifact does not exist")
    try:
        frames = pq.read_table(masks_path, columns=["frame"]).column("frame").to_numpy()
    except (pa.ArrowException, OSError, KeyError) as exc:
        raise ArtifactError(f"{masks_path}: cannot read column 'frame' ({exc})") from exc
    t_len = len(frames)
    if t_len == 0 or not np.array_equal(np.sort(frames), np.arange(t_len)):
        raise ArtifactError(f"{masks_path}: frames are not 0..{t_len - 1}, each once")
    return t_len


def _dense(
    frame: np.ndarray, agent_slot: np.ndarray, kp: np.ndarray, shape: tuple[int, ...], path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into a (T, N, K) array for long-format rows; errors name the bad row."""
    t_len, n_agents, n_kp = shape
    for name, values, hi in (("frame", frame, t_len), ("agent", agent_slot + 1, n_agents + 1)):
        lo = 0 if name == "frame" else 1
        bad = (values < lo) | (values >= hi)
        if bad.any():
            raise _range_error(path, name, int(values[bad][0]), lo, hi, t_len, n_agents)
    flat = (frame * n_agents + agent_slot) * n_kp + kp
    uniq, first, counts = np.unique(flat, return_index=True, return_counts=True)
    if (counts > 1).any():
        i = first[np.argmax(counts > 1)]
        raise _duplicate_error(path, int(frame[i]), int(agent_slot[i]) + 1, int(kp[i]))
    return flat, uniq


def _range_error(
    path: Path, name: str, value: int, lo: int, hi: int, t_len: int, n_agents: int
) -> ArtifactError:
    return ArtifactError(
        f"{path}: column {name!r} has value {value} outside {lo}..{hi - 1} "
        f"(the video has {t_len} frames, the project {n_agents} agents)"
    )


def _duplicate_error(path: Path, frame: int, agent: int, kp: int) -> ArtifactError:
    return ArtifactError(
        f"{path}: more than one row for frame {frame}, agent {agent}, keypoint {kp}"
    )


def _no_keypoints_error(path: Path) -> ArtifactError:
    return ArtifactError(f"{path}: no keypoints (column 'keypoint' is empty or negative)")


def _row_count_error(path: Path, shape: tuple[int, int, int], rows: int, absent: int | None):
    n_frames, n_agents, n_kp = shape
    where = f"frame {absent} has no rows" if absent is not None else "some rows are missing"
    return ArtifactError(
        f"{path}: expected {n_frames * n_agents * n_kp} rows ({n_frames} frames x {n_agents} agents "
        f"x {n_kp} keypoints), got {rows}; {where}"
    )


def heatmaps_series(table: pa.Table, n_frames: int, n_agents: int, path: Path) -> KeypointSeries:
    """Dense (T, N, K) arrays from a ``heatmaps`` table (every frame must be present).

    Agents are the slots 1..``n_agents``; a table whose only agent is 0 holds the whole-frame
    keypoints of the single-agent baseline (``masking: none``) and gives one agent ``a0``.
    """
    cols = {c: table.column(c).to_numpy() for c in ("frame", "agent", "keypoint")}
    agent_ids: tuple[int, ...] = tuple(range(1, n_agents + 1))
    if table.num_rows and cols["agent"].max() == 0:
        agent_ids, n_agents = (0,), 1
        cols["agent"] = cols["agent"] + 1
    n_kp = int(cols["keypoint"].max()) + 1 if table.num_rows else 0
    if n_kp == 0 or cols["keypoint"].min() < 0:
        raise _no_keypoints_error(path)
    shape = (n_frames, n_agents, n_kp)
    flat, _ = _dense(
        cols["frame"].astype(np.int64),
        cols["agent"].astype(np.int64) - 1,
        cols["keypoint"].astype(np.int64),
        shape,
        path,
    )
    if len(flat) != n_frames * n_agents * n_kp:
        present = np.unique(cols["frame"])
        absent = np.setdiff1d(np.arange(n_frames), present)
        raise _row_count_error(path, shape, len(flat), int(absent[0]) if len(absent) else None)
    arrays = {}
    for name in ("x", "y", "confidence", "var_x", "var_y", "cov_xy"):
        out = np.full(n_frames * n_agents * n_kp, np.nan)
        out[flat] = table.column(name).to_numpy(zero_copy_only=False)
        arrays[name] = out.reshape(shape)
    return KeypointSeries(**arrays, agents=agent_ids)


def _sorted_ids(values: list[Any]) -> list[Any]:
    """Agent ids in numeric order when all are integers (or integer strings), else text order."""
    try:
        return sorted(values, key=lambda v: int(str(v)))
    except ValueError:
        return sorted(values, key=str)


def gt_series(
    path: Path, video_id: str, n_agents: int, n_frames: int
) -> tuple[KeypointSeries, dict[str, Any]]:
    """Dense (T, N, K) arrays from a ``keypoints_gt`` table, and the id mapping used.

    Agents map to slots 1..N in sorted order, keypoint names to 0..K-1 in sorted order
    (see :mod:`stages.features`). Frames without a row are missing.
    """
    df = read_keypoints_gt(path, video_id)
    agent_ids = _sorted_ids(list(df["agent"].unique()))
    if len(agent_ids) != n_agents:
        raise KeypointsGTError(
            f"{path}: keypoints_gt of video {video_id!r} has {len(agent_ids)} agent(s) "
            f"({', '.join(map(str, agent_ids[:10]))}), but the project has agents: {n_agents}"
        )
    kp_names = sorted(str(k) for k in df["keypoint"].unique())
    slot = {a: i for i, a in enumerate(agent_ids)}
    kidx = {k: i for i, k in enumerate(kp_names)}
    shape = (n_frames, n_agents, len(kp_names))
    flat, _ = _dense(
        df["frame"].to_numpy(np.int64),
        df["agent"].map(slot).to_numpy(np.int64),
        df["keypoint"].astype(str).map(kidx).to_numpy(np.int64),
        shape,
        path,
    )
    arrays = {}
    for name in ("x", "y"):
        out = np.full(int(np.prod(shape)), np.nan)
        out[flat] = df[name].to_numpy(np.float64)
        arrays[name] = out.reshape(shape)
    mapping = {
        "agents": {f"a{i + 1}": str(a) for i, a in enumerate(agent_ids)},
        "keypoints": {kp_label(i, len(kp_names)): k for i, k in enumerate(kp_names)},
    }
    return KeypointSeries(**arrays), mapping


def tracks_series(table: pa.Table, n_frames: int, n_agents: int, path: Path) -> TrackSeries:
    """Dense (T, N) arrays from a segment ``tracks`` table; NaN where an agent has no row."""
    frame = table.column("frame").to_numpy().astype(np.int64)
    slot = table.column("agent").to_numpy().astype(np.int64) - 1
    flat, _ = _dense(frame, slot, np.zeros_like(frame), (n_frames, n_agents, 1), path)
    arrays = {}
    for name in ("cx", "cy", "area", "angle", "major", "minor"):
        out = np.full(n_frames * n_agents, np.nan)
        out[flat] = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        arrays[name] = out.reshape(n_frames, n_agents)
    return TrackSeries(**arrays)


# ---------------------------------------------------------------- streaming the inputs


class _RowScan:
    """The checks of :func:`_dense` and :func:`heatmaps_series`, on a table read in batches.

    It keeps what those functions' errors report, so the same error is raised for the same
    table: the first out-of-range frame and agent in table order, the duplicate row with the
    lowest (frame, agent, keypoint), the row count and the first frame without a row. That
    needs the rows in frame order (the rows of a frame next to each other); at the first row
    whose frame is lower than the one before, :attr:`in_order` turns False and the scan stops.
    """

    def __init__(self, n_frames: int, n_agents: int):
        self.n_frames = n_frames
        self.n_agents = n_agents
        self.in_order = True
        self.rows = 0
        self.bad_frame: int | None = None  # first frame outside 0..T-1
        self.agent_below_0: int | None = None  # first agent < 0
        self.agent_outside: int | None = None  # first agent outside 1..n_agents
        self.agent_max: int | None = None
        self.kp_min: int | None = None
        self.kp_max: int | None = None
        self.duplicate: tuple[int, int, int] | None = None  # (frame, agent, keypoint)
        self.absent: int | None = None  # first frame 0..T-1 without a row
        self._next = 0  # first frame after those seen
        self._tail: tuple[np.ndarray, ...] | None = None  # rows of the last frame seen

    def add(self, frame: np.ndarray, agent: np.ndarray, kp: np.ndarray) -> bool:
        """Scan one batch (in table order); False, and nothing more, once out of frame order."""
        if not len(frame):
            return True
        if (self._tail is not None and frame[0] < self._tail[0][-1]) or (np.diff(frame) < 0).any():
            self.in_order = False
            return False
        self.rows += len(frame)
        if self.bad_frame is None:
            bad = (frame < 0) | (frame >= self.n_frames)
            if bad.any():
                self.bad_frame = int(frame[bad][0])
        if self.agent_below_0 is None and (agent < 0).any():
            self.agent_below_0 = int(agent[np.argmax(agent < 0)])
        outside = (agent < 1) | (agent > self.n_agents)
        if self.agent_outside is None and outside.any():
            self.agent_outside = int(agent[np.argmax(outside)])
        self.agent_max = (
            int(agent.max()) if self.agent_max is None else max(self.agent_max, int(agent.max()))
        )
        self.kp_min = int(kp.min()) if self.kp_min is None else min(self.kp_min, int(kp.min()))
        self.kp_max = int(kp.max()) if self.kp_max is None else max(self.kp_max, int(kp.max()))
        present = np.unique(frame[(frame >= 0) & (frame < self.n_frames)])
        if self.absent is None and len(present):
            jumps = np.flatnonzero(np.diff(present) > 1)
            if present[0] > self._next:
                self.absent = self._next
            elif len(jumps):
                self.absent = int(present[jumps[0]]) + 1
        if len(present):
            self._next = max(self._next, int(present[-1]) + 1)
        # Duplicates within complete frames; the last frame may go on in the next batch.
        if self._tail is not None:
            frame, agent, kp = (
                np.concatenate([t, b]) for t, b in zip(self._tail, (frame, agent, kp), strict=True)
            )
        cut = int(np.searchsorted(frame, frame[-1]))
        self._duplicates(frame[:cut], agent[:cut], kp[:cut])
        self._tail = (frame[cut:], agent[cut:], kp[cut:])
        return True

    def _duplicates(self, frame: np.ndarray, agent: np.ndarray, kp: np.ndarray) -> None:
        if self.duplicate is not None or not len(frame):
            return
        key = (frame.astype(np.int64) << 32) + ((agent.astype(np.int64) + 32768) << 16) + kp + 32768
        _, first, counts = np.unique(key, return_index=True, return_counts=True)
        if (counts > 1).any():
            i = first[np.argmax(counts > 1)]
            self.duplicate = (int(frame[i]), int(agent[i]), int(kp[i]))

    def finish(self) -> None:
        """After the last batch."""
        if self._tail is not None:
            self._duplicates(*self._tail)
            self._tail = None
        if self.absent is None and self._next < self.n_frames:
            self.absent = self._next


def _scan(batches: Iterator[pa.Table], n_frames: int, n_agents: int) -> _RowScan:
    scan = _RowScan(n_frames, n_agents)
    for batch in batches:
        frame = batch.column("frame").to_numpy().astype(np.int64)
        agent = batch.column("agent").to_numpy().astype(np.int64)
        kp = (
            batch.column("keypoint").to_numpy().astype(np.int64)
            if "keypoint" in batch.column_names
            else np.zeros_like(frame)
        )
        if not scan.add(frame, agent, kp):
            break
    scan.finish()
    return scan


def _heatmaps_layout(scan: _RowScan, path: Path) -> tuple[tuple[int, ...], int]:
    """Agent ids and keypoint count of a scanned heatmaps table; :func:`heatmaps_series`'s
    errors, in its order."""
    n_frames, n_agents = scan.n_frames, scan.n_agents
    agent_ids: tuple[int, ...] = tuple(range(1, n_agents + 1))
    whole_frame = scan.rows > 0 and scan.agent_max == 0
    if whole_frame:
        agent_ids, n_agents = (0,), 1
    n_kp = scan.kp_max + 1 if scan.rows else 0
    if n_kp == 0 or scan.kp_min < 0:
        raise _no_keypoints_error(path)
    if scan.bad_frame is not None:
        raise _range_error(path, "frame", scan.bad_frame, 0, n_frames, n_frames, n_agents)
    if whole_frame:  # heatmaps_series numbers agent 0 as 1, so it reports agent + 1
        bad_agent = None if scan.agent_below_0 is None else scan.agent_below_0 + 1
    else:
        bad_agent = scan.agent_outside
    if bad_agent is not None:
        raise _range_error(path, "agent", bad_agent, 1, n_agents + 1, n_frames, n_agents)
    if scan.duplicate is not None:
        frame, agent, kp = scan.duplicate
        raise _duplicate_error(path, frame, agent + 1 if whole_frame else agent, kp)
    shape = (n_frames, n_agents, n_kp)
    if scan.rows != n_frames * n_agents * n_kp:
        raise _row_count_error(path, shape, scan.rows, scan.absent)
    return agent_ids, n_kp


def _check_tracks(scan: _RowScan, path: Path) -> None:
    """:func:`tracks_series`'s errors for a scanned tracks table, in its order."""
    n_frames, n_agents = scan.n_frames, scan.n_agents
    if scan.bad_frame is not None:
        raise _range_error(path, "frame", scan.bad_frame, 0, n_frames, n_frames, n_agents)
    if scan.agent_outside is not None:
        raise _range_error(path, "agent", scan.agent_outside, 1, n_agents + 1, n_frames, n_agents)
    if scan.duplicate is not None:
        raise _duplicate_error(path, *scan.duplicate)


Block = tuple[int, int, dict[str, np.ndarray]]
"""Frames ``lo..hi-1`` as dense arrays (frames first), by value column."""


def _row_blocks(
    batches: Iterator[pa.Table],
    n_frames: int,
    shape: tuple[int, int],
    agent_offset: int,
    names: list[str],
) -> Iterator[Block]:
    """Dense (F, N, K) blocks of consecutive frames from checked rows in frame order.

    Frames without rows are NaN (tracks; a checked heatmaps table has every frame). A
    frame's rows may be split between two batches: the last frame of a batch waits for the
    next one. ``agent_offset`` is added to ``agent - 1`` (1 for the whole-frame agent 0).
    """
    n_agents, n_kp = shape
    lo = 0
    tail: pa.Table | None = None

    def block(rows: pa.Table | None, hi: int) -> Block:
        arrays = {name: np.full((hi - lo) * n_agents * n_kp, np.nan) for name in names}
        if rows is not None and rows.num_rows:
            frame = rows.column("frame").to_numpy().astype(np.int64) - lo
            slot = rows.column("agent").to_numpy().astype(np.int64) - 1 + agent_offset
            kp = (
                rows.column("keypoint").to_numpy().astype(np.int64)
                if "keypoint" in rows.column_names
                else 0
            )
            flat = (frame * n_agents + slot) * n_kp + kp
            for name in names:
                arrays[name][flat] = rows.column(name).to_numpy().astype(np.float64)
        return lo, hi, {k: v.reshape(hi - lo, n_agents, n_kp) for k, v in arrays.items()}

    for batch in batches:
        if not batch.num_rows:
            continue
        if tail is not None:
            batch = pa.concat_tables([tail, batch])
        frame = batch.column("frame").to_numpy()
        cut = int(np.searchsorted(frame, frame[-1]))
        if cut:
            hi = int(frame[-1])
            yield block(batch.slice(0, cut), hi)
            lo = hi
        tail = batch.slice(cut)
    yield block(tail, n_frames)


class _Rolling:
    """The frames of a chunk's window, from dense blocks in frame order; earlier frames are
    let go."""

    def __init__(self, blocks: Iterator[Block]):
        self._blocks = blocks
        self._lo = 0
        self._hi = 0
        self._arrays: dict[str, np.ndarray] | None = None

    def window(self, start: int, stop: int) -> dict[str, np.ndarray]:
        parts = []
        if self._arrays is not None:
            parts.append({k: v[start - self._lo :] for k, v in self._arrays.items()})
        while self._hi < stop:
            lo, hi, arrays = next(self._blocks)
            if lo != self._hi:
                raise AssertionError(f"block of frames {lo}..{hi - 1} after frame {self._hi - 1}")
            parts.append(arrays)
            self._hi = hi
        self._arrays = {
            k: np.concatenate([p[k] for p in parts]) if len(parts) > 1 else parts[0][k]
            for k in parts[0]
        }
        self._lo = start
        return {k: v[: stop - start] for k, v in self._arrays.items()}


@dataclass
class _Source:
    """Keypoints or tracks of one video, read again for each pass over the chunks.

    ``blocks(names)`` yields the value columns ``names`` as dense blocks in frame order.
    """

    blocks: Callable[[list[str]], Iterator[Block]]
    agents: tuple[int, ...] | None = None
    n_kp: int = 1

    def windows(self, chunks: list[Chunk], names: list[str]) -> Iterator[dict[str, np.ndarray]]:
        rolling = _Rolling(self.blocks(names))
        for chunk in chunks:
            yield rolling.window(chunk.start, chunk.stop)


def _dense_source(arrays: dict[str, np.ndarray | None], **kw: Any) -> _Source:
    """A source of whole-video arrays (read whole: ground truth, or a table out of order)."""
    n_frames = next(iter(arrays.values())).shape[0]
    return _Source(
        lambda names: iter(
            [(0, n_frames, {n: arrays[n] for n in names if arrays.get(n) is not None})]
        ),
        **kw,
    )


def _out_of_order(path: Path) -> None:
    log.warning(
        "%s: rows are not in frame order; the table is read whole (memory grows with the video)",
        path,
    )


def _heatmaps_source(ctx: StageContext, n_frames: int, n_agents: int) -> _Source:
    """The heatmaps table, checked in one pass over its index columns, then read in batches."""
    path = ctx.upstream_path("heatmaps")
    index = ["frame", "agent", "keypoint"]
    scan = _scan(
        ctx.iter_table("heatmaps", columns=index, batch_rows=BATCH_ROWS), n_frames, n_agents
    )
    if not scan.in_order:
        _out_of_order(path)
        kp = heatmaps_series(ctx.read_table("heatmaps"), n_frames, n_agents, path)
        return _dense_source(
            {n: getattr(kp, n) for n in KEYPOINT_VALUES}, agents=kp.agents, n_kp=kp.shape[2]
        )
    agents, n_kp = _heatmaps_layout(scan, path)

    def blocks(names: list[str]) -> Iterator[Block]:
        batches = ctx.iter_table("heatmaps", columns=index + names, batch_rows=BATCH_ROWS)
        return _row_blocks(batches, n_frames, (len(agents), n_kp), int(agents == (0,)), names)

    return _Source(blocks, agents=agents, n_kp=n_kp)


def _tracks_source(ctx: StageContext, n_frames: int, n_agents: int) -> _Source:
    """The segment tracks table, checked in one pass over its index columns, then read in
    batches."""
    path = ctx.upstream_path("segment", "tracks")
    index = ["frame", "agent"]
    batches = ctx.iter_table("segment", "tracks", columns=index, batch_rows=BATCH_ROWS)
    scan = _scan(batches, n_frames, n_agents)
    if not scan.in_order:
        _out_of_order(path)
        tracks = tracks_series(ctx.read_table("segment", "tracks"), n_frames, n_agents, path)
        return _dense_source({n: getattr(tracks, n)[..., None] for n in TRACK_VALUES})
    _check_tracks(scan, path)

    def blocks(names: list[str]) -> Iterator[Block]:
        batches = ctx.iter_table("segment", "tracks", columns=index + names, batch_rows=BATCH_ROWS)
        return _row_blocks(batches, n_frames, (n_agents, 1), 0, names)

    return _Source(blocks)


def run(ctx: StageContext) -> None:
    """Compute the features of ``ctx.video`` and write them (one row per frame)."""
    cfg = ctx.config
    video = ctx.video
    n_agents = ctx.project.agents
    t0 = time.perf_counter()
    n_frames = video_frames(ctx.upstream_path("segment", "masks"))
    fps = video.fps if video.fps is not None else probe(video.source).fps
    if cfg.source == "gt":
        if video.keypoints_gt is None:
            raise KeypointsGTError(
                f"{ctx.project.path}: stages.features.source is 'gt', but video {video.id!r} has no keypoints_gt"
            )
        kp, mapping = gt_series(video.keypoints_gt, video.id, n_agents, n_frames)
        ctx.info["gt_mapping"] = mapping
        if cfg.include_confidence or cfg.include_covariance:
            log.warning(
                "%s: ground-truth keypoints have no confidence or covariance; those columns are left out",
                video.id,
            )
        keypoints = _dense_source({"x": kp.x, "y": kp.y}, agents=kp.agents, n_kp=kp.shape[2])
    else:
        keypoints = _heatmaps_source(ctx, n_frames, n_agents)
    tracks = _tracks_source(ctx, n_frames, n_agents) if cfg.mask_features else None
    stream = ChunkedFeatures(fps, cfg, n_frames, len(keypoints.agents), CHUNK_FRAMES)
    names = ["x", "y"]
    names += ["confidence"] if cfg.include_confidence else []
    names += ["var_x", "var_y", "cov_xy"] if cfg.include_covariance else []

    def kp_windows(names: list[str]) -> Iterator[KeypointSeries]:
        for w in keypoints.windows(stream.chunks, names):
            yield KeypointSeries(**{n: w.get(n) for n in KEYPOINT_VALUES}, agents=keypoints.agents)

    if stream.needs_orientation:
        stream.orient(kp_windows(["x", "y"]))
    track_windows: Iterator[TrackSeries | None] = (
        (
            TrackSeries(**{n: w[n][..., 0] for n in TRACK_VALUES})
            for w in tracks.windows(stream.chunks, list(TRACK_VALUES))
        )
        if tracks is not None
        else itertools.repeat(None)
    )
    n_features = 0
    with ctx.table_writer("") as writer:
        for chunk, features in zip(
            stream.chunks,
            stream.compute(zip(kp_windows(names), track_windows, strict=False)),
            strict=True,
        ):
            n = chunk.core_stop - chunk.core_start
            writer.write(
                pa.table(
                    {
                        "video_id": pa.array([video.id] * n, pa.string()),
                        "frame": pa.array(
                            np.arange(chunk.core_start, chunk.core_stop, dtype=np.int32)
                        ),
                        **{name: pa.array(values) for name, values in features.items()},
                    }
                )
            )
            n_features = len(features)
    seconds = time.perf_counter() - t0
    ctx.info.update(
        {
            "frames": n_frames,
            "fps": fps,
            "features": n_features,
            "keypoints": keypoints.n_kp,
            "seconds": round(seconds, 3),
        }
    )
    log.info("%s: %d features x %d frames in %.2f s", video.id, n_features, n_frames, seconds)
