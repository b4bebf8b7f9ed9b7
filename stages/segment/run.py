"""The segment stage function: segment (or import) one video, write masks and tracks."""

from __future__ import annotations

import logging
import math
import os
import tempfile
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from evaluation.mask_quality import quality_warning
from pipeline.masks import (
    MASKS_SCHEMA,
    SparseLabelPng,
    decode_label_map,
    encode_label_map,
    relabel,
)
from pipeline.progress import progress
from pipeline.stage import StageContext
from pipeline.store import atomic_write_bytes
from pipeline.video import Clip, iter_frames, prefetch, probe
from stages.segment import ABSENT, RELINKED, TRACKS_SCHEMA, UNCERTAIN, SegmentConfig
from stages.segment.background import BackgroundModel, SegmentError
from stages.segment.detection import check_agent_count, fit_model, no_animal_error, segment_shape
from stages.segment.framewise import segment_video_framewise
from stages.segment.heading import heading_lag, resolve_heading
from stages.segment.importers.base import import_masks
from stages.segment.measure import ABSENT_SHAPE
from stages.segment.quality import QUALITY_COLUMNS, ContactSheet, quality_table, untracked_area
from stages.segment.tracking.relink import relink
from stages.segment.tracking.tracker import Observation, Tracker

log = logging.getLogger(__name__)

BATCH = 256  # frames per Parquet row group of the masks file

MASKS_GROUP_BYTES = 2**20
"""Bytes of label maps per row group of the masks artifact: the writer gathers this much
before it writes (at the default 4 MB the masks phase of an hour of video peaked 9.8 MB over
its start, at 1 MB 6.7 MB); the masks' readers read a few frames at a time."""


def run(ctx: StageContext) -> None:
    """Write ``<video>.masks.parquet`` and ``<video>.tracks.parquet`` for ``ctx.video``."""
    config: SegmentConfig = ctx.config
    t0 = time.perf_counter()
    if config.method == "background" and not config.tracking:
        info = segment_video_framewise(
            ctx.video.source,
            ctx.video.id,
            ctx.project.agents,
            config,
            masks_writer=lambda: ctx.table_writer("masks", row_group_bytes=MASKS_GROUP_BYTES),
            roi_mask=config.roi_mask_path(ctx.project),
            fps=ctx.video.fps,
        )
    elif config.method == "background":
        info = segment_video(
            ctx.video.source,
            ctx.video.id,
            ctx.project.agents,
            config,
            masks_writer=lambda: ctx.table_writer("masks", row_group_bytes=MASKS_GROUP_BYTES),
            tracks_writer=lambda: ctx.table_writer("tracks"),
            work_dir=ctx.out_dir,
            roi_mask=config.roi_mask_path(ctx.project),
            fps=ctx.video.fps,
        )
    else:
        info = import_masks(
            config.method,
            config.source_path(ctx.project, ctx.video),
            ctx.video.source,
            ctx.video.id,
            ctx.project.agents,
            config,
            masks_writer=lambda: ctx.table_writer("masks", row_group_bytes=MASKS_GROUP_BYTES),
            fps=ctx.video.fps,
        )
    tracks = info.pop("tracks", None)
    if tracks is None:  # segment_video wrote them in row groups; what the summary reads
        tracks = pq.read_table(ctx.path("tracks"), columns=list(QUALITY_COLUMNS))
    else:
        ctx.write_table("tracks", tracks)
    untracked = info.pop("untracked", None)
    fps = info.pop("fps")
    quality = quality_table(
        ctx.video.id, tracks, ctx.project.agents, fps, info.get("animal_area"), untracked
    )
    ctx.write_table("quality", quality)
    sheet = info.pop("sheet", None)
    if sheet is not None:
        ctx.record_file(atomic_write_bytes(ctx.out_dir / f"{ctx.video.id}.sheet.png", sheet))
    warning = quality_warning(ctx.video.id, quality)
    if warning is not None:
        log.warning("%s", warning)
        info["warning"] = warning
    info["seconds"] = round(time.perf_counter() - t0, 3)
    ctx.info.update(info)


class _ProvisionalMasks:
    """Label maps with provisional slot numbers, spooled to a hidden Parquet file.

    Each frame arrives as its placed masks; painting and PNG encoding run in a worker thread
    (zlib and OpenCV release the GIL), at most ``pending`` frames behind, so memory stays
    bounded.
    """

    def __init__(
        self,
        work_dir: Path,
        video_id: str,
        height: int,
        width: int,
        n_agents: int,
        pending: int = 8,
    ):
        fd, name = tempfile.mkstemp(
            prefix=f".{video_id}.masks.", suffix=".provisional", dir=work_dir
        )
        os.close(fd)
        self.path = Path(name)
        self.video_id = video_id
        self.height, self.width = height, width
        self._png = SparseLabelPng(height, width) if n_agents < 256 else None
        self._writer = pq.ParquetWriter(self.path, MASKS_SCHEMA)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="png")
        self._pending: deque = deque()
        self._max_pending = pending
        self._rows: list[tuple[int, int, int, bytes]] = []

    def _encode(self, placed: list[tuple[int, int, int, np.ndarray]]) -> bytes:
        if self._png is not None:
            return self._png.encode(placed)
        labels = np.zeros((self.height, self.width), np.uint16)
        for slot, x0, y0, mask in placed:
            labels[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]][mask] = slot
        return encode_label_map(labels)

    def add(self, frame: int, placed: list[tuple[int, int, int, np.ndarray]]) -> None:
        """Queue frame ``frame``: its ``(slot, x0, y0, mask)`` placements, in slot order."""
        job = self._pool.submit(self._encode, placed)
        self._pending.append((frame, self.height, self.width, job))
        while len(self._pending) > self._max_pending:
            self._collect()

    def _collect(self) -> None:
        frame, h, w, fut = self._pending.popleft()
        self._rows.append((frame, h, w, fut.result()))
        if len(self._rows) >= BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        frames, hs, ws, pngs = zip(*self._rows, strict=True)
        self._writer.write_table(
            pa.table(
                {
                    "video_id": pa.array([self.video_id] * len(frames), pa.string()),
                    "frame": pa.array(frames, pa.int32()),
                    "height": pa.array(hs, pa.int32()),
                    "width": pa.array(ws, pa.int32()),
                    "labels_png": pa.array(pngs, pa.binary()),
                },
                schema=MASKS_SCHEMA,
            )
        )
        self._rows = []

    def close(self) -> None:
        while self._pending:
            self._collect()
        self._flush()
        self._writer.close()

    def batches(self) -> Iterator[pa.RecordBatch]:
        # pre_buffer=False: by default the reader fetches every row group up front, which for an
        # hour of label maps is the whole spool in memory.
        yield from pq.ParquetFile(self.path, pre_buffer=False).iter_batches(batch_size=BATCH)

    def remove(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        self.path.unlink(missing_ok=True)


def segment_video(
    path: Path,
    video_id: str,
    n_agents: int,
    config: SegmentConfig,
    masks_writer,
    tracks_writer,
    work_dir: Path,
    roi_mask: Path | None = None,
    stop: int | None = None,
    fps: float | None = None,
) -> dict:
    """Segment and track a video with the background method.

    The data path: fit the background model (:func:`~stages.segment.detection.fit_model`);
    segment and track every frame in provisional slots, spooling the masks (:func:`_track`);
    check what was found (:func:`_check_detections`); relink identities after contacts
    (:func:`_relink`); write the masks (:func:`_write_masks`) and the tracks
    (:func:`_write_tracks`) in the final slots.

    Parameters
    ----------
    path
        Video file or frame folder, or a frame range of one (:class:`pipeline.video.Clip`:
        tracked with ``config.heading_context`` frames of its file each side, which are
        dropped from the outputs).
    video_id
        Id written into every row.
    n_agents
        Agent slots (``fixed``) or their maximum (``variable``).
    config
        The stage's settings.
    masks_writer
        Makes the :class:`pipeline.store.TableWriter` of the masks artifact (called once the
        masks are ready, so a failed run leaves no temporary file).
    tracks_writer
        Makes the :class:`pipeline.store.TableWriter` of the tracks artifact (likewise).
    work_dir
        Folder for the provisional masks spool (the stage's output folder).
    roi_mask
        Resolved ``roi_mask`` image path.
    stop
        Segment only frames ``0 <= i < stop`` (benchmarks; the stage does whole videos).
    fps
        The project's frame rate for the video (``None``: the container's); sets the time
        window of the motion that resolves the heading.

    Returns
    -------
    A dict of run facts for the manifest, plus ``"untracked"`` (per frame, the foreground
    area where no agent is) and ``"sheet"`` (the contact sheet, PNG bytes).
    """
    t_start = time.perf_counter()
    length = probe(path, fps).n_frames if stop is None else stop
    source, skip, keep = _with_context(path, config.heading_context if stop is None else 0)
    model = fit_model(path, length, n_agents, config, roi_mask)
    video_info = probe(source, fps)
    n_hint = video_info.n_frames if stop is None else stop
    sheet = ContactSheet(keep if keep is not None else max(1, n_hint - skip))
    t_fit = time.perf_counter()
    spool = _ProvisionalMasks(work_dir, video_id, model.height, model.width, n_agents)
    # OpenCV's worker pool costs more than it saves on the small crops worked here, and the
    # decoder's own threads keep the other cores busy (+6% frames/s on the fly video).
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        frames = iter_frames(source, stop=stop, gray=True, on_mismatch=config.frame_count_check)
        frames = progress(prefetch(frames), desc=f"segment {video_id}", total=n_hint)
        tracked = _track(frames, path, n_agents, model, config, spool, sheet, skip, keep, n_hint)
        spool.close()
        t_pass = time.perf_counter()
        _check_detections(tracked, path, n_agents, model, config)
        mapping, swaps, doubtful = _relink(tracked, n_agents, model, config)
        t_relink = time.perf_counter()
        _write_masks(masks_writer, spool, mapping, skip, keep)
        flags = _write_tracks(
            tracks_writer, tracked, mapping, swaps, doubtful, video_id, video_info.fps, skip, keep
        )
    finally:
        cv2.setNumThreads(cv_threads)
        spool.remove()
    n_frames = len(flags)
    untracked = np.array(tracked.untracked[skip : skip + n_frames])
    t_end = time.perf_counter()
    return {
        "untracked": untracked,
        "sheet": sheet.png(mapping, model.height, model.width),
        "fps": video_info.fps,
        "frames": n_frames,
        "method": "background",
        "background": config.background,
        "polarity": model.polarity,
        "threshold": round(model.threshold, 2),
        "animal_area": round(model.animal_area, 1),
        "absent_rows": int((flags & 1).sum()),
        "merged_rows": int((flags & 2 > 0).sum()),
        "uncertain_rows": int((flags & 8 > 0).sum()),
        "relinks": len(swaps),
        "timing": {
            "background_s": round(t_fit - t_start, 3),
            "track_s": round(t_pass - t_fit, 3),
            "relink_s": round(t_relink - t_pass, 3),
            "write_s": round(t_end - t_relink, 3),
        },
    }


TRACK_BATCH_ROWS = 8192
"""Rows of the tracks gathered from the tracking arrays at a time (the writer gathers them
into row groups): each costs its columns twice over while they are cast."""

_SHAPE_INTS = ("area", "x0", "y0", "x1", "y1")
_SHAPE_FLOATS = ("cx", "cy", "angle", "major", "minor")


class _Tracked:
    """What the tracking pass found, per frame and provisional slot (before relinking).

    Kept in typed (frames, slots) arrays (a few dozen bytes per agent and frame, not Python
    objects), allocated once for the probed frame count: grown by appending, the arrays of
    an hour of video left the freed blocks of every reallocation in the heap (45 MB where the
    values are 24 MB). The pages of an array count only once written, so the unused tail of a
    generous estimate costs nothing; a video longer than its probe grows them by half again.
    """

    def __init__(self, n_agents: int, capacity: int):
        self.n_agents = n_agents
        self.n_frames = 0
        self._capacity = max(1, capacity)

        def slots(dtype) -> np.ndarray:
            return np.empty((self._capacity, n_agents), dtype)

        # Int32 and float32 where only the tracks table (int32, float32) reads a value; float64
        # where the relinker or the heading computes with it, so the outputs stay the same.
        self.shape = {k: slots(np.int32) for k in _SHAPE_INTS} | {
            k: slots(np.float64) for k in _SHAPE_FLOATS
        }
        self.score, self.flags = slots(np.float32), slots(np.int32)
        self.present = slots(bool)
        # The body core's ellipse (angle, major, minor) where one was measured, else NaN.
        self.axis = (slots(np.float64), slots(np.float64), slots(np.float64))
        self.has_axis = slots(bool)
        self.bright = slots(np.float64)  # the relinker's appearance cue, with area and length
        self.groups = slots(np.int32)  # shared merged blob, else -1
        self._detected = np.empty(self._capacity, np.int32)  # blobs per frame, vs agent count
        self._untracked = np.empty(self._capacity, np.int64)  # foreground where no agent is

    @property
    def detected(self) -> np.ndarray:
        return self._detected[: self.n_frames]

    @property
    def untracked(self) -> np.ndarray:
        return self._untracked[: self.n_frames]

    def _grow(self) -> None:
        self._capacity += self._capacity // 2 + 1

        def grown(a: np.ndarray) -> np.ndarray:
            out = np.empty((self._capacity, *a.shape[1:]), a.dtype)
            out[: self.n_frames] = a[: self.n_frames]
            return out

        self.shape = {k: grown(v) for k, v in self.shape.items()}
        self.score, self.flags, self.present = map(grown, (self.score, self.flags, self.present))
        self.axis = tuple(map(grown, self.axis))
        self.has_axis, self.bright, self.groups = map(
            grown, (self.has_axis, self.bright, self.groups)
        )
        self._detected, self._untracked = grown(self._detected), grown(self._untracked)

    def add(
        self, obs: list[Observation], n_blobs: int, gray: np.ndarray, fore, heading_axis: str
    ) -> list[tuple[int, int, int, np.ndarray]]:
        """Record the next frame's observations; return their ``(slot, x0, y0, mask)`` placements.

        ``n_blobs``: how many blobs the frame had; its untracked area is set by the caller
        (:meth:`set_untracked`) once the placements are known.
        """
        if self.n_frames == self._capacity:
            self._grow()
        t = self.n_frames
        self.n_frames += 1
        self._detected[t] = n_blobs
        placed = []  # (slot, x0, y0, mask), painted in slot order by the spool
        for s, o in enumerate(obs):
            seg = o.segment
            if seg is None:
                shape, axis, score, bright = ABSENT_SHAPE, None, 0.0, math.nan
            else:
                y1, x1 = seg.y0 + seg.mask.shape[0], seg.x0 + seg.mask.shape[1]
                placed.append((s + 1, seg.x0, seg.y0, seg.mask))
                shape, axis = segment_shape(seg, fore, heading_axis)
                score = math.exp(-o.cost)
                bright = float(gray[seg.y0 : y1, seg.x0 : x1][seg.mask].mean())
            for k, column in self.shape.items():
                column[t, s] = getattr(shape, k)
            self.score[t, s] = score
            self.flags[t, s] = o.flags
            self.present[t, s] = seg is not None
            self.has_axis[t, s] = axis is not None
            for column, v in zip(self.axis, ("angle", "major", "minor"), strict=True):
                column[t, s] = math.nan if axis is None else getattr(axis, v)
            self.bright[t, s] = bright
            self.groups[t, s] = o.group if seg is not None else -1
        return placed

    def set_untracked(self, area: int) -> None:
        """The foreground area of the last frame where no agent is."""
        self._untracked[self.n_frames - 1] = area

    def column(self, values: np.ndarray) -> np.ndarray:
        """One per-slot column as a (frames, slots) array (a view)."""
        return values[: self.n_frames]

    def features(self) -> np.ndarray:
        """The relinker's cues (area, brightness, length), (frames, slots, 3), NaN where absent."""
        cues = np.empty((self.n_frames, self.n_agents, 3))
        for i, values in enumerate((self.shape["area"], self.bright, self.shape["major"])):
            cues[:, :, i] = self.column(values)  # no temporary copy of each cue
        cues[~self.column(self.present)] = math.nan
        return cues


def _track(
    frames: Iterator[tuple[int, np.ndarray]],
    path,
    n_agents: int,
    model: BackgroundModel,
    config: SegmentConfig,
    spool: _ProvisionalMasks,
    sheet: ContactSheet,
    skip: int,
    keep: int | None,
    n_hint: int,
) -> _Tracked:
    """Segment and track every frame in provisional slots (:class:`Tracker`).

    The masks of the frames in range (``skip <= i < skip + keep``; the others are context
    frames) go to ``spool`` and are offered to the contact ``sheet``. ``n_hint``: the frames
    expected (the probe's count), for which the arrays are allocated.
    """
    tracker = Tracker(
        n_agents,
        model.animal_area,
        mode=config.agents_mode,
        max_speed=config.max_speed,
        weight_distance=config.weight_distance,
        weight_iou=config.weight_iou,
        weight_area=config.weight_area,
        max_missing=config.max_missing,
        split=config.split,
        split_thin=config.split_thin,
    )
    tracked = _Tracked(n_agents, n_hint)
    expected = 0
    for i, gray in frames:
        if i != expected:
            raise SegmentError(f"{path}: frame {i} arrived after frame {expected - 1}")
        expected += 1
        blobs, fore = model.detect(gray)
        obs = tracker.update(i, blobs, gray)
        placed = tracked.add(obs, len(blobs), gray, fore, config.heading_axis)
        tracked.set_untracked(untracked_area(blobs, placed))
        if i >= skip and (keep is None or i < skip + keep):  # context frames: no masks
            spool.add(i, placed)
            flags = [o.flags | (ABSENT if o.segment is None else 0) for o in obs]
            sheet.offer(i - skip, i, gray, placed, sheet.badness(flags))
    return tracked


def _check_detections(
    tracked: _Tracked, path, n_agents: int, model: BackgroundModel, config: SegmentConfig
) -> None:
    """Raise for a pass with no frames or no animal; warn when the agent count looks wrong."""
    n_frames = tracked.n_frames
    if n_frames == 0:
        raise SegmentError(f"{path}: the video has no frames")
    check_agent_count(tracked.detected, n_agents, config.agents_mode, path)
    found = int(np.isfinite(tracked.column(tracked.shape["cx"])).sum())
    if found == 0:
        raise no_animal_error(path, n_frames, model)


def _relink(
    tracked: _Tracked, n_agents: int, model: BackgroundModel, config: SegmentConfig
) -> tuple[np.ndarray, list[tuple[int, tuple[int, ...]]], np.ndarray]:
    """The final slot of each provisional slot per frame, the swaps and the doubtful frames.

    See :func:`relink`; without the relinker nothing is swapped or doubted.
    """
    if not config.relink:
        return (
            np.tile(np.arange(n_agents), (tracked.n_frames, 1)),
            [],
            np.zeros((tracked.n_frames, n_agents), bool),
        )
    return relink(
        tracked.column(tracked.shape["cx"]),  # relink copies what it swaps
        tracked.column(tracked.shape["cy"]),
        tracked.features(),
        tracked.column(tracked.groups),
        math.sqrt(model.animal_area),
        margin=config.relink_margin,
        areas=tracked.column(tracked.shape["area"]),
    )


def _write_masks(
    masks_writer, spool: _ProvisionalMasks, mapping: np.ndarray, skip: int, keep: int | None
) -> None:
    """Write the spooled label maps in their final slots, without the context frames."""
    with masks_writer() as writer:
        for batch in spool.batches():
            table = _in_range(_remap_batch(batch, mapping), skip, keep)
            if table.num_rows:
                writer.write(table)


def _write_tracks(
    tracks_writer,
    tracked: _Tracked,
    mapping: np.ndarray,
    swaps: list[tuple[int, tuple[int, ...]]],
    doubtful: np.ndarray,
    video_id: str,
    fps: float,
    skip: int,
    keep: int | None,
) -> np.ndarray:
    """Write the tracks of the frames in range in their final slots; return their flags.

    The rows :class:`~stages.segment.measure.TrackRows` would make (frame after frame, slot
    after slot; an absent shape carries ``ABSENT`` and score 0; the head/tail axis is the body
    core's where one was measured), gathered from the tracking pass's arrays
    :data:`TRACK_BATCH_ROWS` rows at a time: the whole table of an hour of video (15 MB beside
    the 26 MB of arrays) never exists. The heading needs each agent's whole track, so it is
    resolved first, one agent at a time. ``doubtful`` (F, N, provisional slots) adds the
    ``UNCERTAIN`` flag: the relinker's episodes that no cue decided; a swap frame ``RELINKED``.
    Context frames (``skip``, ``keep``: see :func:`_with_context`) are tracked but not
    written. Returns the (frames, slots) flags of the frames written.
    """
    n_frames, n_agents = mapping.shape
    # source[t, f]: the provisional slot whose values go to final slot f in frame t.
    source = np.empty_like(mapping)
    np.put_along_axis(source, mapping, np.broadcast_to(np.arange(n_agents), mapping.shape), 1)

    def final(values: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """(frames, final slots) of one per-slot array, for ``rows`` of frames."""
        return np.take_along_axis(tracked.column(values)[rows], source[rows], axis=1)

    absent = final(tracked.shape["area"]) == 0
    flags = final(tracked.flags)
    flags |= np.where(final(doubtful), UNCERTAIN, 0).astype(flags.dtype)
    if swaps:
        flags[sorted({t for t, _ in swaps})] |= RELINKED
    flags[absent] |= ABSENT
    present = (flags & ABSENT) == 0
    heading = np.empty((n_frames, n_agents), np.float32)
    lag, every = heading_lag(fps), np.arange(n_frames)
    for f in range(n_agents):
        # One agent's whole track at a time (what resolve_heading reads), gathered 1-D.
        def track(values: np.ndarray, f: int = f) -> np.ndarray:
            return tracked.column(values)[every, source[:, f]]

        # The head/tail axis: the body core's ellipse where one was measured and the agent is.
        core = track(tracked.has_axis) & ~absent[:, f]
        angle, major, minor = (
            np.where(core, track(values), track(tracked.shape[name]))
            for values, name in zip(tracked.axis, ("angle", "major", "minor"), strict=True)
        )
        elongation = np.full(n_frames, math.inf)
        np.divide(major, minor, out=elongation, where=minor > 0)
        del major, minor, core
        heading[:, f] = resolve_heading(
            track(tracked.shape["cx"]),
            track(tracked.shape["cy"]),
            angle,
            present[:, f],
            frames=every,
            lag=lag,
            elongation=elongation,
        )
    first = skip
    last = n_frames if keep is None else min(n_frames, skip + keep)
    step = max(1, TRACK_BATCH_ROWS // n_agents)
    with tracks_writer() as writer:
        for a in range(first, last, step):
            rows = slice(a, min(a + step, last))
            n = rows.stop - rows.start
            values = {
                "frame": np.repeat(np.arange(a - skip, a - skip + n), n_agents),  # from 0
                "agent": np.tile(np.arange(1, n_agents + 1), n),
                **{k: final(tracked.shape[k], rows) for k in (*_SHAPE_INTS, *_SHAPE_FLOATS)},
                "heading": heading[rows],
                "score": np.where(absent[rows], 0.0, final(tracked.score, rows)),
                "flags": flags[rows],
            }
            arrays = [pa.repeat(pa.scalar(video_id, pa.string()), n * n_agents)]
            for field in TRACKS_SCHEMA:
                if field.name != "video_id":
                    column = values[field.name].ravel().astype(field.type.to_pandas_dtype())
                    arrays.append(pa.array(column, field.type))
            writer.write(pa.Table.from_arrays(arrays, schema=TRACKS_SCHEMA))
    return flags[first:last]


def _with_context(path, context: int):
    """What to read for ``path``: a frame range widened by ``context`` frames each side.

    Returns the source to read, the frames read before the range, and the range's length
    (``None``: to the end of the file). Anything but a frame range is read as it is.
    """
    if not isinstance(path, Clip) or context == 0:
        return path, 0, None
    start = max(0, path.start - context)
    stop = None
    if path.stop is not None:
        stop = path.stop + context
        n_file = probe(path.path).n_frames  # the container's count: past it, read to the end
        if n_file <= 0 or stop >= n_file:
            stop = None
    keep = None if path.stop is None else path.stop - path.start
    return Clip(path.path, start, stop), path.start - start, keep


def _in_range(table: pa.Table, skip: int, keep: int | None) -> pa.Table:
    """Rows of frames ``skip <= frame < skip + keep``, renumbered from 0 (context dropped)."""
    if skip == 0 and keep is None:
        return table
    import pyarrow.compute as pc

    frame = table.column("frame")
    inside = pc.greater_equal(frame, skip)
    if keep is not None:
        inside = pc.and_(inside, pc.less(frame, skip + keep))
    table = table.filter(inside)
    i = table.schema.get_field_index("frame")
    shifted = pc.subtract(table.column("frame"), pa.scalar(skip, table.schema.field(i).type))
    return table.set_column(i, table.schema.field(i), shifted)


def _remap_batch(batch: pa.RecordBatch, mapping: np.ndarray) -> pa.Table:
    """Re-number the provisional label maps of a batch by ``mapping`` (F, N) where it is not identity."""
    table = pa.Table.from_batches([batch])
    frames = table.column("frame").to_numpy()
    ident = np.arange(mapping.shape[1])
    if all(np.array_equal(mapping[f], ident) for f in frames):
        return table
    pngs = table.column("labels_png").to_pylist()
    out = []
    for f, png in zip(frames, pngs, strict=True):
        if np.array_equal(mapping[f], ident):
            out.append(png)
        else:
            lut = {s + 1: int(mapping[f, s]) + 1 for s in range(mapping.shape[1])}
            out.append(encode_label_map(relabel(decode_label_map(png), lut)))
    idx = table.schema.get_field_index("labels_png")
    return table.set_column(idx, "labels_png", pa.array(out, pa.binary()))
