"""Write a synthetic dataset: videos, ground-truth tables and a ready project YAML.

Layout under ``out_dir``::

    project.yaml                       workdir ``work``, one entry per video, ``stages: {}``
    synth.json                         the SynthConfig, keypoint names, skeleton, label shares
    videos/synth00.mp4                 (or videos/synth00/000000.png ... with frame_format png)
    gt/synth00.keypoints.parquet       video_id, frame int32, agent int16 (1..N), keypoint str,
                                       x y float32, visible bool; every agent, keypoint and frame
    gt/synth00.masks.parquet           the segment masks contract (agent slot = identity)
    labels/synth00.parquet             video_id, frame int32, behavior str: one row per frame,
                                       'other' rows included

The first ``videos - test_videos`` videos are the train split, the rest the test split.
Every file is written atomically, so an interrupted run leaves no half-written artifact.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from evaluation.synth.behaviour import LABELS, shares
from evaluation.synth.config import SynthConfig
from evaluation.synth.world import World
from pipeline.keypoints_gt import KEYPOINTS_GT as KEYPOINTS_GT_SPEC
from pipeline.labels import LABELS as LABELS_SPEC
from pipeline.masks import MASKS_SCHEMA, encode_label_map
from pipeline.progress import progress
from pipeline.project_file import project_document, video_entry, write_project_file
from pipeline.store import TableSpec, TableWriter, atomic_write_bytes, write_table

logger = logging.getLogger(__name__)

# The project's input contracts, shared with the importers.
KEYPOINTS_GT_SCHEMA = KEYPOINTS_GT_SPEC.schema
LABELS_SCHEMA = LABELS_SPEC.schema

_MASK_BATCH = 256  # rows per Parquet row group of the masks table


def keypoints_table(world: World, visible: np.ndarray) -> pa.Table:
    """The ground-truth keypoints of ``world`` as a contract table (frame, agent, keypoint order)."""
    T, N, K = visible.shape
    xy = world.keypoints.reshape(-1, 2)
    names = pa.array(list(world.keypoint_names), pa.string())
    return pa.table(
        {
            "video_id": pa.array([world.video_id] * (T * N * K), pa.string()),
            "frame": pa.array(np.repeat(np.arange(T, dtype=np.int32), N * K)),
            "agent": pa.array(np.tile(np.repeat(np.arange(1, N + 1, dtype=np.int16), K), T)),
            "keypoint": names.take(pa.array(np.tile(np.arange(K), T * N))),
            "x": pa.array(xy[:, 0].astype(np.float32)),
            "y": pa.array(xy[:, 1].astype(np.float32)),
            "visible": pa.array(visible.reshape(-1)),
        },
        schema=KEYPOINTS_GT_SCHEMA,
    )


def labels_table(world: World) -> pa.Table:
    """One row per frame: the focal pair's behaviour ('other' included)."""
    return pa.table(
        {
            "video_id": pa.array([world.video_id] * world.n_frames, pa.string()),
            "frame": pa.array(np.arange(world.n_frames, dtype=np.int32)),
            "behavior": pa.array(list(world.labels), pa.string()),
        },
        schema=LABELS_SCHEMA,
    )


class _FrameSink:
    """Writes frames to an mp4 (OpenCV ``mp4v``) or a PNG folder, moved into place on close."""

    def __init__(self, path: Path, fmt: str, fps: float, size: tuple[int, int]):
        import cv2

        self.cv2, self.path, self.fmt = cv2, path, fmt
        path.parent.mkdir(parents=True, exist_ok=True)
        # OpenCV picks the container from the suffix, so the temporary name keeps ".mp4".
        suffix = ".mp4" if fmt == "mp4" else ""
        self.tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{suffix}")
        if fmt == "mp4":
            self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
            if not self.writer.isOpened():
                raise OSError(f"{path}: OpenCV cannot open an mp4v video writer")
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp.mkdir()
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        bgr = self.cv2.cvtColor(rgb, self.cv2.COLOR_RGB2BGR)
        if self.fmt == "mp4":
            self.writer.write(bgr)
        elif not self.cv2.imwrite(str(self.tmp / f"{self.count:06d}.png"), bgr):
            raise OSError(f"{self.tmp}: cannot write frame {self.count}")
        self.count += 1

    def commit(self) -> None:
        if self.fmt == "mp4":
            self.writer.release()
            os.replace(self.tmp, self.path)
            return
        if self.path.is_dir():
            shutil.rmtree(self.path)
        elif self.path.exists():
            self.path.unlink()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        if self.fmt == "mp4":
            self.writer.release()
            self.tmp.unlink(missing_ok=True)
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)


def write_video(world: World, out_dir: Path) -> dict[str, Any]:
    """Render one world into ``out_dir``; return its project-file entry (relative paths)."""
    cfg, vid = world.cfg, world.video_id
    video_rel = f"videos/{vid}.mp4" if cfg.frame_format == "mp4" else f"videos/{vid}"
    kp_rel, masks_rel, labels_rel = (
        f"gt/{vid}.keypoints.parquet",
        f"gt/{vid}.masks.parquet",
        f"labels/{vid}.parquet",
    )
    visible = np.zeros((world.n_frames, world.agents, len(world.keypoint_names)), bool)
    sink = _FrameSink(out_dir / video_rel, cfg.frame_format, world.fps, (world.width, world.height))
    batch: list[tuple[int, bytes]] = []

    def flush(writer: TableWriter) -> None:
        writer.write(
            pa.table(
                {
                    "video_id": pa.array([vid] * len(batch), pa.string()),
                    "frame": pa.array([f for f, _ in batch], pa.int32()),
                    "height": pa.array([world.height] * len(batch), pa.int32()),
                    "width": pa.array([world.width] * len(batch), pa.int32()),
                    "labels_png": pa.array([png for _, png in batch], pa.binary()),
                },
                schema=MASKS_SCHEMA,
            )
        )
        batch.clear()

    try:
        with TableWriter(out_dir / masks_rel, TableSpec(MASKS_SCHEMA)) as masks:
            for fr in progress(world.frames(), desc=vid, total=world.n_frames):
                sink.write(fr.rgb)
                visible[fr.index] = fr.visible
                batch.append((fr.index, encode_label_map(fr.label_map)))
                if len(batch) >= _MASK_BATCH:
                    flush(masks)
            if batch:
                flush(masks)
    except BaseException:
        sink.abort()
        raise
    sink.commit()
    write_table(out_dir / kp_rel, keypoints_table(world, visible), TableSpec(KEYPOINTS_GT_SCHEMA))
    write_table(out_dir / labels_rel, labels_table(world), TableSpec(LABELS_SCHEMA))
    return video_entry(
        out_dir,
        vid,
        out_dir / video_rel,
        world.split,
        fps=world.fps,
        labels=out_dir / labels_rel,
        keypoints_gt=out_dir / kp_rel,
        masks_gt=out_dir / masks_rel,
    )


def make_dataset(out_dir: str | Path, cfg: SynthConfig) -> Path:
    """Generate ``cfg.videos`` synthetic videos with ground truth under ``out_dir``.

    Parameters
    ----------
    out_dir
        Output folder (created if needed); files of an earlier run with the same names are
        replaced.
    cfg
        What to generate.

    Returns
    -------
    The path of the written ``project.yaml`` (load it with :func:`pipeline.config.load_project`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries, label_shares = [], {}
    body = None
    for i in range(cfg.videos):
        world = World(cfg, i)
        body = world.body
        logger.info("rendering %s (%s, %d frames)", world.video_id, world.split, world.n_frames)
        entries.append(write_video(world, out_dir))
        label_shares[world.video_id] = {
            k: round(v, 4) for k, v in shares(world.schedule, world.n_frames).items()
        }
    assert body is not None
    info = {
        "config": cfg.to_dict(),
        "body_length_px": body.length,
        "keypoints": list(body.keypoints),
        "skeleton": [list(e) for e in body.skeleton],
        "behaviours": list(LABELS),
        "label_shares": label_shares,
        "conventions": {
            "actor": "labels describe what agent 1 does to agent 2",
            "pixels": "keypoint (x, y) lies in pixel (floor(x + 0.5), floor(y + 0.5))",
            "visible": "inside the frame and not covered by another agent",
        },
    }
    atomic_write_bytes(out_dir / "synth.json", (json.dumps(info, indent=2) + "\n").encode())
    path = write_project_file(
        out_dir / "project.yaml",
        project_document(cfg.agents, entries, workdir="work", stages={}),
        [f"Synthetic dataset written by `bkind synth` (seed {cfg.seed}); see synth.json."],
    )
    logger.info("wrote %s (%d videos)", path, cfg.videos)
    return path
