"""Training data of the discovery stage: preprocessed frame pairs, cached once per run.

Each training video is decoded once, in order; the frames (or agent crops) that some pair needs
are letterboxed (or cropped) to the network input size together with their label maps and kept in
memory up to ``cache_mb``; beyond that they go to a memory-mapped file in the stage folder, so
an epoch never re-decodes video.

Samples:

- ``input: frame``: one sample per frame; its label map keeps the agent slots (0 background,
  n = agent n); a pair is (t, t+T) for every gap T.
- ``input: crop``: samples are crops around one agent
  (:func:`stages.discover.geometry.agent_crop`) with a 0/1 map of that agent alone (other agents
  in the crop are background); a pair is (agent n at t, agent n at t+T). With ``crop_window:
  same`` both frames are cut with the window of the agent at t (frame t+T's crop in that window
  is a sample of its own), so the agent's motion shows in the pair; with ``own`` each frame is
  cut around the agent's own pose at that time. ``align: heading`` takes each agent's heading
  from the segment tracks (``VideoSource.tracks``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch

from pipeline.errors import BkindError
from pipeline.masks import iter_masks
from pipeline.progress import progress
from pipeline.video import Clip, iter_frames, probe
from stages.discover.geometry import Pose, agent_crop, letterbox_image, mask_pose, warp_labels

log = logging.getLogger(__name__)


class DataError(BkindError):
    """The training videos or masks cannot make training pairs."""


@dataclass(frozen=True)
class VideoSource:
    """One training video, its masks file and (for ``align: heading``) its tracks file."""

    video_id: str
    video: Path | Clip
    masks: Path
    tracks: Path | None = None


@dataclass
class TrainingData:
    """Preprocessed samples and the pairs drawn from them.

    Attributes
    ----------
    images
        (M, S, S, 3) uint8 (an in-memory array or a memory map).
    labels
        (M, S, S) uint8 label maps (frame mode: agent slots; crop mode: the cropped agent = 1).
    pairs
        (P, 2) rows of ``images`` forming (I_t, I_t+T) pairs.
    index
        (M, 3) int64: video number, frame and agent (0 in frame mode) of each sample (with
        ``crop_window: same`` a frame can have several samples: one per window it is cut with).
    mode
        ``frame`` or ``crop``.
    n_agents
        Agents per video (label values 1..n_agents are used in frame mode).
    crop_size
        Crop side in frame pixels (crop mode), else ``None``.
    video_ids
        Video id of each video number.
    fingerprint
        Identifies the data, so a checkpoint is only resumed on the same data.
    """

    images: np.ndarray
    labels: np.ndarray
    pairs: np.ndarray
    index: np.ndarray
    mode: str
    n_agents: int
    crop_size: float | None = None
    video_ids: list[str] = field(default_factory=list)
    fingerprint: str = ""


def _mask_frames(path: Path) -> np.ndarray:
    try:
        frames = pq.read_table(path, columns=["frame"]).column("frame").to_numpy()
    except Exception as exc:
        raise DataError(f"{path}: cannot read the masks' frame column ({exc})") from exc
    if len(frames) and np.any(np.diff(frames) <= 0):
        raise DataError(f"{path}: mask rows must be sorted by frame with no duplicates")
    return frames.astype(np.int64)


def _poses(
    path: Path, n_agents: int, wanted: set[int], headings: dict[tuple[int, int], float] | None
) -> dict[tuple[int, int], Pose]:
    """Pose of every agent in the wanted frames of one masks file (with its heading, if given)."""
    poses: dict[tuple[int, int], Pose] = {}
    for f, lab in progress(iter_masks(path), desc=f"poses {path.name}"):
        if f not in wanted:
            continue
        for a in range(1, n_agents + 1):
            pose = mask_pose(lab == a)
            if pose is None:
                continue
            if headings is not None:
                h = headings.get((f, a), float("nan"))
                if not np.isfinite(h):
                    raise DataError(
                        f"{path}: frame {f}: agent {a} has a mask but no heading in the segment "
                        "tracks (re-run segment: masks and tracks disagree)"
                    )
                pose = replace(pose, heading=h)
            poses[(f, a)] = pose
    return poses


def read_headings(path: Path) -> dict[tuple[int, int], float]:
    """``(frame, agent) -> heading`` of a segment tracks file (absent agents are left out)."""
    try:
        t = pq.read_table(path, columns=["frame", "agent", "heading"])
    except Exception as exc:
        raise DataError(
            f"{path}: cannot read the tracks' frame, agent and heading columns ({exc}); "
            "align: heading needs the segment stage's tracks (re-run segment)"
        ) from exc
    f, a, h = (t.column(c).to_numpy(zero_copy_only=False) for c in ("frame", "agent", "heading"))
    ok = np.isfinite(h)
    return {(int(fi), int(ai)): float(hi) for fi, ai, hi in zip(f[ok], a[ok], h[ok], strict=True)}


def _allocate(
    shape: tuple[int, ...], cache_mb: int, used: list[int], cache_dir: Path | None, name: str
):
    nbytes = int(np.prod(shape))
    if sum(used) + nbytes <= cache_mb * 2**20 or cache_dir is None:
        used.append(nbytes)
        return np.zeros(shape, np.uint8)
    cache_dir.mkdir(parents=True, exist_ok=True)
    log.info(
        "training cache exceeds cache_mb=%d: memory-mapping %s (%.0f MB)",
        cache_mb,
        name,
        nbytes / 2**20,
    )
    return np.lib.format.open_memmap(
        cache_dir / f"{name}.npy", mode="w+", dtype=np.uint8, shape=shape
    )


def build_training_data(
    sources: Sequence[VideoSource],
    cfg,
    n_agents: int,
    cache_dir: Path | None = None,
) -> TrainingData:
    """Decode the training videos once and preprocess every sample that a pair needs.

    Parameters
    ----------
    sources
        The training videos with their masks (``segment/<id>.masks.parquet``).
    cfg
        The :class:`stages.discover.DiscoverConfig`.
    n_agents
        Agents per video (the project's ``agents``).
    cache_dir
        Folder for the memory-mapped cache when the samples exceed ``cfg.cache_mb``.
    """
    size = cfg.image_size
    crop = cfg.input == "crop"
    # Pass 1: which samples the pairs need (and, for crops, every agent's pose).
    plans = []
    for vi, src in enumerate(sources):
        info = probe(src.video)
        frames = _mask_frames(src.masks)
        have = set(frames.tolist())
        starts = [t for t in frames.tolist() if t % cfg.frame_stride == 0]
        gap_pairs = [
            (t, t + g)
            for t in starts
            for g in cfg.gaps()
            if t + g in have and t + g < info.n_frames
        ]
        if not gap_pairs:
            continue
        needed = sorted({f for p in gap_pairs for f in p})
        headings = None
        if crop and cfg.align == "heading":
            if src.tracks is None:
                raise DataError(f"{src.video_id}: align: heading needs the segment tracks file")
            headings = read_headings(src.tracks)
        poses = _poses(src.masks, n_agents, set(needed), headings) if crop else {}
        plans.append((vi, src, info, gap_pairs, needed, poses))
    crop_size = None
    if crop:
        radii = [p.radius for plan in plans for p in plan[5].values()]
        if not radii:
            raise DataError("input: crop: no agent masks in the training frames")
        crop_size = float(cfg.crop_size or cfg.crop_scale * 2 * np.percentile(radii, 95))
        log.info("crop size %.1f frame pixels", crop_size)

    # A sample key is (video, frame, agent, frame whose window cuts it); frame mode: agent 0.
    same = crop and cfg.crop_window == "same"
    keys: list[tuple[int, int, int, int]] = []
    pair_keys: list[tuple[tuple[int, int, int, int], tuple[int, int, int, int]]] = []
    for vi, _src, _info, gap_pairs, needed, poses in plans:
        if crop:
            for t, u in gap_pairs:
                for a in range(1, n_agents + 1):
                    if (t, a) in poses and (u, a) in poses:
                        pair_keys.append(((vi, t, a, t), (vi, u, a, t if same else u)))
            keys.extend(sorted({k for pk in pair_keys for k in pk if k[0] == vi}))
        else:
            pair_keys.extend(((vi, t, 0, t), (vi, u, 0, u)) for t, u in gap_pairs)
            keys.extend((vi, f, 0, f) for f in needed)
    if not pair_keys:
        gaps = ", ".join(map(str, cfg.gaps()))
        raise DataError(
            f"no training pairs: the train videos ({', '.join(s.video_id for s in sources)}) have no "
            f"frames t with masks at t and t + {gaps}"
            + (" and the same agent in both" if crop else "")
        )
    row = {k: i for i, k in enumerate(keys)}
    used: list[int] = []
    images = _allocate((len(keys), size, size, 3), cfg.cache_mb, used, cache_dir, "images")
    labels = _allocate((len(keys), size, size), cfg.cache_mb, used, cache_dir, "labels")

    # Pass 2: decode each video once, in order, and fill the cache.
    by_frame: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for r, (vi, f, a, wf) in enumerate(keys):
        by_frame.setdefault((vi, f), []).append((a, wf, r))
    for vi, src, _info, _gap_pairs, needed, poses in plans:
        wanted = set(needed)
        frames_iter = iter_frames(src.video, needed[0], needed[-1] + 1)
        current = (-1, None)
        for f, lab in progress(iter_masks(src.masks), desc=f"cache {src.video_id}", total=None):
            if f not in wanted:
                continue
            while current[0] < f:
                try:
                    current = next(frames_iter)
                except StopIteration:
                    raise DataError(
                        f"{src.video}: video ends before frame {f} of {src.masks}"
                    ) from None
            img = current[1]
            if lab.shape != img.shape[:2]:
                raise DataError(
                    f"{src.masks}: frame {f}: label map is {lab.shape[1]}x{lab.shape[0]}, "
                    f"video {src.video} is {img.shape[1]}x{img.shape[0]}"
                )
            if crop:
                reduced: dict = {}  # this frame's area-reduced copy, shared by its crops
                for a, wf, r in by_frame.get((vi, f), []):
                    images[r], labels[r], _ = agent_crop(
                        img,
                        lab,
                        a,
                        poses[(wf, a)],
                        crop_size,
                        size,
                        cfg.align,
                        cfg.isolate,
                        reduced,
                    )
            else:
                r = row[(vi, f, 0, f)]
                images[r], affine = letterbox_image(img, size, cfg.letterbox)
                lab8 = np.where(lab <= n_agents, lab, 0).astype(np.uint8)
                labels[r] = warp_labels(lab8, affine, size)
    pairs = np.array([(row[a], row[b]) for a, b in pair_keys], dtype=np.int64)
    log.info("%d training pairs from %d samples", len(pairs), len(keys))
    return TrainingData(
        images=images,
        labels=labels,
        pairs=pairs,
        index=np.array(keys, dtype=np.int64).reshape(-1, 4)[:, :3],
        mode="crop" if crop else "frame",
        n_agents=n_agents,
        crop_size=crop_size,
        video_ids=[s.video_id for s in sources],
    )


def epoch_order(n_pairs: int, n_samples: int, seed: int, epoch: int) -> np.ndarray:
    """Pair indices of one epoch: concatenated random permutations, ``n_samples`` long."""
    rng = np.random.default_rng([seed, epoch, 0x5EED])
    reps = -(-n_samples // n_pairs)
    return np.concatenate([rng.permutation(n_pairs) for _ in range(reps)])[:n_samples]


class EpochSampler(torch.utils.data.Sampler):
    """Yields ``(epoch, position, pair)`` keys from ``start`` on, so a resumed epoch skips nothing."""

    def __init__(self, order: np.ndarray, epoch: int, start: int):
        self.order, self.epoch, self.start = order, epoch, start

    def __iter__(self):
        for pos in range(self.start, len(self.order)):
            yield (self.epoch, pos, int(self.order[pos]))

    def __len__(self) -> int:
        return len(self.order) - self.start


class PairDataset(torch.utils.data.Dataset):
    """Frame pairs with the pair-wise identical augmentations of the config.

    Indexed by the keys of :class:`EpochSampler`; the augmentation of a key depends only on
    (seed, epoch, position), so runs are reproducible with any number of workers.
    """

    def __init__(self, data: TrainingData, cfg):
        self.data, self.cfg = data, cfg

    def __len__(self) -> int:
        return len(self.data.pairs)

    def __getitem__(self, key: tuple[int, int, int]) -> dict[str, torch.Tensor]:
        epoch, pos, i = key
        a, b = self.data.pairs[i]
        imgs = [np.array(self.data.images[a]), np.array(self.data.images[b])]
        labs = [np.array(self.data.labels[a]), np.array(self.data.labels[b])]
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, epoch, pos])
        u = rng.random(5)
        if cfg.augment_flip:
            if u[0] < 0.5:
                imgs, labs = [x[:, ::-1] for x in imgs], [x[:, ::-1] for x in labs]
            if u[1] < 0.5:
                imgs, labs = [x[::-1] for x in imgs], [x[::-1] for x in labs]
        if cfg.augment_rotate:
            s = cfg.image_size
            m = cv2.getRotationMatrix2D(
                ((s - 1) / 2, (s - 1) / 2), (2 * u[2] - 1) * cfg.augment_rotate, 1.0
            )
            imgs = [
                cv2.warpAffine(np.ascontiguousarray(x), m, (s, s), flags=cv2.INTER_LINEAR)
                for x in imgs
            ]
            labs = [
                cv2.warpAffine(np.ascontiguousarray(x), m, (s, s), flags=cv2.INTER_NEAREST)
                for x in labs
            ]
        if cfg.augment_brightness:
            f = 1.0 + (2 * u[3] - 1) * cfg.augment_brightness
            imgs = [np.clip(x.astype(np.float32) * f, 0, 255).astype(np.uint8) for x in imgs]
        return {
            "img_t": torch.from_numpy(np.ascontiguousarray(imgs[0])).permute(2, 0, 1),
            "img_u": torch.from_numpy(np.ascontiguousarray(imgs[1])).permute(2, 0, 1),
            "lab_t": torch.from_numpy(np.ascontiguousarray(labs[0])),
            "lab_u": torch.from_numpy(np.ascontiguousarray(labs[1])),
        }


def agent_masks(labels: torch.Tensor, n: int, mode: str) -> torch.Tensor:
    """(B, S, S) label maps -> (B, N, S, S) bool masks (frame mode: slots 1..n; crop: the one agent)."""
    if mode == "crop":
        return (labels > 0)[:, None]
    slots = torch.arange(1, n + 1, device=labels.device, dtype=labels.dtype)
    return labels[:, None] == slots[None, :, None, None]
