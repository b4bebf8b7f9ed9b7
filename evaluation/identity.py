"""Identity and mask metrics: per-agent mask IoU, IDF1, ID switches, keypoint consistency.

All functions compare a predicted label-map sequence (agent slots 1..N, as in the masks
contract) with ground truth: ground-truth label maps (:func:`mask_metrics`) or ground-truth
point tracks such as a thorax keypoint per animal (:func:`keypoint_consistency`). Slots and
ground-truth ids are matched by one global assignment over the whole video (so a slot that
follows the wrong animal for part of the video is penalised, as in IDF1), except for ID
switches, which use the per-frame matching of CLEAR-MOT.

References: Ristani et al. 2016 (IDF1), Bernardin & Stiefelhagen 2008 (CLEAR-MOT ID switches).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
from scipy.optimize import linear_sum_assignment

from pipeline.keypoints_gt import POINT_COLUMNS
from pipeline.masks import iter_masks


def _label_maps(source) -> Iterable[tuple[int, np.ndarray]]:
    if isinstance(source, str | Path | pa.Table):
        return iter_masks(source)
    return source


@dataclass
class MaskMetrics:
    """Result of :func:`mask_metrics`.

    Attributes
    ----------
    mapping
        Ground-truth id -> predicted slot (best global assignment on summed IoU); ids
        without a slot are missing.
    iou
        Ground-truth id -> mean IoU with its slot over the frames where the id is present
        (a frame where the slot is empty counts 0).
    idf1
        IDF1 with "match" meaning per-frame IoU >= ``iou_threshold``.
    idtp, idfp, idfn
        Identity true positives, false positives, false negatives (frame-agent counts).
    id_switches
        CLEAR-MOT identity switches, summed over ground-truth ids.
    frames
        Number of frames compared.
    present
        Ground-truth id -> number of compared frames in which the id is present.
    found
        Ground-truth id -> share of the frames where the id is present in which its slot
        (``mapping``) overlaps it with IoU >= the threshold (0 for an id without a slot).
    """

    mapping: dict[int, int]
    iou: dict[int, float]
    idf1: float
    idtp: int
    idfp: int
    idfn: int
    id_switches: int
    frames: int
    per_frame_iou: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0, 0)))
    present: dict[int, int] = field(default_factory=dict)
    found: dict[int, float] = field(default_factory=dict)

    @property
    def mean_iou(self) -> float:
        """Mean over ground-truth ids of their mean IoU."""
        return float(np.mean(list(self.iou.values()))) if self.iou else float("nan")


def frame_iou(gt: np.ndarray, pred: np.ndarray, n_gt: int, n_pred: int) -> np.ndarray:
    """(n_gt, n_pred) IoU between every ground-truth id 1..n_gt and slot 1..n_pred."""
    if gt.shape != pred.shape:
        raise ValueError(
            f"label maps differ in size: ground truth {gt.shape}, prediction {pred.shape}"
        )
    g = np.clip(gt.astype(np.int64), 0, n_gt + 1).ravel()
    p = np.clip(pred.astype(np.int64), 0, n_pred + 1).ravel()
    g[g > n_gt] = 0
    p[p > n_pred] = 0
    joint = np.bincount(g * (n_pred + 1) + p, minlength=(n_gt + 1) * (n_pred + 1))
    joint = joint.reshape(n_gt + 1, n_pred + 1)
    inter = joint[1:, 1:].astype(float)
    area_g = joint[1:, :].sum(axis=1)[:, None]
    area_p = joint[:, 1:].sum(axis=0)[None, :]
    union = area_g + area_p - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def mask_metrics(
    pred, gt, n_agents: int, n_gt: int | None = None, iou_threshold: float = 0.5
) -> MaskMetrics:
    """Compare predicted label maps with ground-truth label maps.

    Parameters
    ----------
    pred, gt
        Masks files / tables (masks contract) or iterables of ``(frame, label_map)``.
        Frames are paired by index; a frame missing on either side is an error.
    n_agents
        Number of predicted slots.
    n_gt
        Number of ground-truth ids (default ``n_agents``).
    iou_threshold
        IoU at which a frame's prediction counts as a match for IDF1 and ID switches.

    Raises
    ------
    ValueError
        When frames differ between the two sides or label maps differ in size.
    """
    n_gt = n_agents if n_gt is None else n_gt
    # Per frame only the IoU matrix and which ids are present are kept (8 G P + G bytes a
    # frame, in arrays that double as they fill: no Python object per frame); the mean IoU
    # of each id needs its slot, known only after the whole video.
    iou = np.zeros((0, n_gt, n_agents))
    gpres = np.zeros((0, n_gt), bool)
    frames, n_pred_dets, switches = 0, 0, 0
    last: dict[int, int] = {}
    end = (None, None)
    for (fg, g), (fp, p) in itertools.zip_longest(
        _label_maps(gt), _label_maps(pred), fillvalue=end
    ):
        if fg is None or fp is None:
            side = "ground truth" if fg is None else "prediction"
            raise ValueError(
                f"{side} ends before frame {fp if fg is None else fg} of the other side"
            )
        if fg != fp:
            raise ValueError(f"frames differ: ground truth frame {fg} against predicted frame {fp}")
        if frames == len(iou):
            iou = np.concatenate(
                [iou, np.zeros_like(iou, shape=(max(frames, 64),) + iou.shape[1:])]
            )
            gpres = np.concatenate([gpres, np.zeros_like(gpres, shape=(max(frames, 64), n_gt))])
        iou[frames] = frame_iou(g, p, n_gt, n_agents)
        gpres[frames] = (
            np.bincount(g.ravel().clip(0, n_gt + 1), minlength=n_gt + 2)[1 : n_gt + 1] > 0
        )
        n_pred_dets += int(
            (
                np.bincount(p.ravel().clip(0, n_agents + 1), minlength=n_agents + 2)[
                    1 : n_agents + 1
                ]
                > 0
            ).sum()
        )
        switches += _frame_switches(iou[frames], iou_threshold, last)
        frames += 1
    if not frames:
        raise ValueError("no frames to compare")
    iou, gpres = iou[:frames], gpres[:frames]  # (F, G, P), (F, G)
    # Global mapping: maximise summed IoU over the video.
    total = iou.sum(axis=0)
    rows, cols = linear_sum_assignment(-total)
    mapping = {int(r) + 1: int(c) + 1 for r, c in zip(rows, cols, strict=True) if total[r, c] > 0}
    mean_iou = {}
    n_present: dict[int, int] = {}
    found: dict[int, float] = {}
    for g in range(n_gt):
        present = gpres[:, g]
        if not present.any():
            continue
        slot = mapping.get(g + 1)
        vals = iou[present, g, slot - 1] if slot else np.zeros(int(present.sum()))
        mean_iou[g + 1] = float(vals.mean())
        n_present[g + 1] = int(present.sum())
        found[g + 1] = float((vals >= iou_threshold).mean())
    # IDF1 over binary matches (IoU >= threshold), with its own optimal global mapping.
    match = iou >= iou_threshold
    idtp_matrix = match.sum(axis=0)
    r, c = linear_sum_assignment(-idtp_matrix)
    idtp = int(idtp_matrix[r, c].sum())
    n_gt_dets = int(gpres.sum())
    idfn, idfp = n_gt_dets - idtp, n_pred_dets - idtp
    denom = 2 * idtp + idfp + idfn
    idf1 = 2 * idtp / denom if denom else 1.0
    return MaskMetrics(
        mapping=mapping,
        iou=mean_iou,
        idf1=float(idf1),
        idtp=idtp,
        idfp=idfp,
        idfn=idfn,
        id_switches=switches,
        frames=frames,
        per_frame_iou=iou,
        present=n_present,
        found=found,
    )


def id_switches(similarity: np.ndarray, threshold: float) -> int:
    """CLEAR-MOT identity switches from per-frame similarities (F, G, P).

    Each frame is matched on its own (Hungarian on similarity, pairs below ``threshold``
    dropped); a switch is a ground-truth id matched to a different slot than at its previous
    match.
    """
    last: dict[int, int] = {}
    return sum(_frame_switches(sim, threshold, last) for sim in similarity)


def _frame_switches(sim: np.ndarray, threshold: float, last: dict[int, int]) -> int:
    """The switches of one frame's (G, P) similarities; ``last`` (id -> slot) is updated."""
    r, c = linear_sum_assignment(-sim)
    switches = 0
    for g, p in zip(r, c, strict=True):
        if sim[g, p] < threshold:
            continue
        if g in last and last[g] != p:
            switches += 1
        last[g] = p
    return switches


@dataclass
class KeypointConsistency:
    """Result of :func:`keypoint_consistency`.

    Attributes
    ----------
    consistency
        Share of (frame, track) pairs with a valid point in which the track's assigned slot's
        mask contains the point: the identity-consistency figure.
    covered
        Share of valid (frame, track) pairs whose point lies in some agent's mask (any slot):
        separates mask misses from identity errors.
    per_track
        Track -> its consistency.
    mapping
        Track -> slot (best global assignment on containment counts).
    points
        Number of valid (frame, track) pairs.
    """

    consistency: float
    covered: float
    per_track: dict
    mapping: dict
    points: int


def keypoint_consistency(masks, points: pd.DataFrame, n_agents: int) -> KeypointConsistency:
    """How consistently each slot's mask contains the same ground-truth track's point.

    Parameters
    ----------
    masks
        Masks file / table or iterable of ``(frame, label_map)``.
    points
        Columns ``frame``, ``track`` (any hashable id), ``x``, ``y`` in pixels: one point per
        track and frame (e.g. the thorax); NaN coordinates are skipped.
    n_agents
        Number of slots.

    Returns
    -------
    KeypointConsistency
        After the best global track -> slot assignment (on counts of containing frames).
    """
    for col in ("frame", "track", "x", "y"):
        if col not in points.columns:
            raise ValueError(f"points: missing column {col!r}")
    pts = points.dropna(subset=["x", "y"])
    tracks = sorted(pts["track"].unique(), key=str)
    tindex = {t: i for i, t in enumerate(tracks)}
    by_frame = {f: g for f, g in pts.groupby("frame")}
    counts = np.zeros((len(tracks), n_agents + 1), np.int64)  # column 0: background
    valid = np.zeros(len(tracks), np.int64)
    for f, labels in _label_maps(masks):
        g = by_frame.get(f)
        if g is None:
            continue
        h, w = labels.shape
        xs = np.round(g["x"].to_numpy()).astype(int)
        ys = np.round(g["y"].to_numpy()).astype(int)
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        ti = g["track"].map(tindex).to_numpy()
        valid += np.bincount(ti, minlength=len(tracks))
        vals = np.zeros(len(xs), np.int64)
        vals[inside] = labels[ys[inside], xs[inside]]
        vals[vals > n_agents] = 0
        np.add.at(counts, (ti, vals), 1)
    rows, cols = linear_sum_assignment(-counts[:, 1:])
    mapping = {tracks[r]: int(c) + 1 for r, c in zip(rows, cols, strict=True)}
    hits = {tracks[r]: int(counts[r, c + 1]) for r, c in zip(rows, cols, strict=True)}
    total = int(valid.sum())
    per_track = {
        t: hits.get(t, 0) / valid[i] if valid[i] else float("nan") for i, t in enumerate(tracks)
    }
    return KeypointConsistency(
        consistency=sum(hits.values()) / total if total else float("nan"),
        covered=float(counts[:, 1:].sum() / total) if total else float("nan"),
        per_track=per_track,
        mapping=mapping,
        points=total,
    )


def keypoints_gt_points(keypoints: pd.DataFrame, keypoint: str | None = None) -> pd.DataFrame:
    """Points for :func:`keypoint_consistency` from a ``keypoints_gt`` table.

    Parameters
    ----------
    keypoints
        Columns ``frame``, ``agent``, ``keypoint``, ``x``, ``y`` (the keypoints_gt contract).
    keypoint
        Which keypoint stands for the animal (e.g. ``"thorax"``); ``None``: the mean of all
        of an agent's visible keypoints in the frame.
    """
    for col in POINT_COLUMNS:
        if col not in keypoints.columns:
            raise ValueError(f"keypoints: missing column {col!r}")
    kp = keypoints
    if "visible" in kp.columns:
        kp = kp[kp["visible"].astype(bool)]
    if keypoint is not None:
        names = set(kp["keypoint"].astype(str))
        if keypoint not in names:
            raise ValueError(
                f"keypoints: no keypoint {keypoint!r} (have {', '.join(sorted(names))})"
            )
        kp = kp[kp["keypoint"].astype(str) == keypoint]
    out = kp.groupby(["frame", "agent"], as_index=False)[["x", "y"]].mean()
    return out.rename(columns={"agent": "track"})


def pooled_mask_metrics(results: Iterable[MaskMetrics]) -> dict[str, float]:
    """Figures of several videos' :class:`MaskMetrics` taken together.

    Parameters
    ----------
    results
        One :func:`mask_metrics` result per video (each with its own slot mapping).

    Returns
    -------
    dict
        ``mask_IoU`` (mean IoU over every frame and ground-truth id present, so each
        video weighs by its frames), ``IDF1`` (from the summed identity counts),
        ``ID_switches`` (summed), ``found`` (share of present (frame, id) pairs matched by
        the id's slot) and ``frames`` (summed); NaN figures without any frame.
    """
    results = list(results)
    present = sum(n for r in results for n in r.present.values())
    iou = sum(r.iou[g] * n for r in results for g, n in r.present.items())
    found = sum(r.found[g] * n for r in results for g, n in r.present.items())
    idtp = sum(r.idtp for r in results)
    denom = 2 * idtp + sum(r.idfp + r.idfn for r in results)
    nan = float("nan")
    return {
        "mask_IoU": iou / present if present else nan,
        "IDF1": 2 * idtp / denom if denom else nan,
        "ID_switches": float(sum(r.id_switches for r in results)) if results else nan,
        "found": found / present if present else nan,
        "frames": float(sum(r.frames for r in results)),
    }
