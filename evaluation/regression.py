r"""Keypoint regression: how much pose do the discovered keypoints (or the masks) carry?

A linear regressor without bias maps inputs of a frame to the ground-truth keypoints of the
same frame. It is fitted on the frames of the train videos and scored on the frames of the
test videos, as in B-KinD / B-KinD-multi.

Inputs :math:`X` (one row per frame, every agent at once):

* discovered keypoints: :math:`(x_{a,k} / W,\ y_{a,k} / H)` for every agent :math:`a` and
  keypoint :math:`k` (:func:`keypoint_matrix`);
* mask centroid baseline: :math:`(c_x / W,\ c_y / H)` per agent (:func:`mask_centroid_inputs`);
* mask ellipse baseline: :math:`(c_x / W,\ c_y / H,\ \cos 2\theta,\ \sin 2\theta,\
  \mathrm{major} / D,\ \mathrm{minor} / D)` per agent, with :math:`\theta` the ellipse
  orientation and :math:`D = \max(W, H)` (:func:`mask_ellipse_inputs`).  :math:`2\theta`
  because an ellipse at :math:`\theta` and at :math:`\theta + \pi` is the same ellipse.

Targets :math:`Y`: the ground-truth points normalised the same way,
:math:`(x^{gt}_{j} / W,\ y^{gt}_{j} / H)` for every GT agent and body part :math:`j`.
:math:`W, H` are the width and height of the video the frame comes from.

Fit: for each output column :math:`o`, ``LinearRegression(fit_intercept=False)`` solves
:math:`\min_{w_o} \sum_{t \in T_o} (X_t w_o - Y_{t,o})^2` over the train frames
:math:`T_o` where that output exists and every input is finite.

Scores over the test frames (:math:`V` = the set of (frame, GT point) pairs whose GT point
exists and whose inputs are all finite; :math:`\hat{\cdot}` the prediction):

.. math::

    \%\text{-MSE} = 100 \cdot \frac{1}{2|V|} \sum_{(t,j) \in V}
        \left[(\hat x_{t,j} - x_{t,j})^2 + (\hat y_{t,j} - y_{t,j})^2\right]
    \quad\text{(normalised coordinates)}

    \text{pixel error} = \frac{1}{|V|} \sum_{(t,j) \in V}
        \sqrt{\big(W(\hat x_{t,j} - x_{t,j})\big)^2 + \big(H(\hat y_{t,j} - y_{t,j})\big)^2}

and the same two sums restricted to one body part (over all agents) for the per-part table.

Identities: mask slots are numbered per video (slot 1 of one video need not be the animal
that is slot 1 of another), while a regression fitted on one video's columns is applied to
another's. So the ground-truth agents of each video are first matched to its mask slots
(:func:`match_gt_agents`: the slot whose mask centroid is nearest to the agent's keypoints, in
most frames), and the targets are ordered by slot: "the animal in slot 1", "in slot 2", ...

Missing values:

* a missing GT point (no row, NaN x or y, or ``visible`` False) is left out of its own
  output's fit and score only; the frame still counts for every other output (real trackers
  miss some point in most frames);
* a frame with any non-finite *input* (an agent absent from the masks or the keypoints) is
  left out of fit and score for all outputs, because a linear model has no value to put in
  its place that would not bias the others; the number of such frames is reported
  (``dropped_train`` / ``dropped_test``) so a reader sees how much was not scored.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
from sklearn.linear_model import LinearRegression

from pipeline.errors import BkindError
from pipeline.masks import iter_masks

logger = logging.getLogger(__name__)


def _size_array(size: tuple[float, float] | np.ndarray, n: int, what: str) -> np.ndarray:
    """``(n, 2)`` float array of (width, height) per row from a pair or an array."""
    arr = np.asarray(size, dtype=np.float64)
    if arr.shape == (2,):
        arr = np.broadcast_to(arr, (n, 2))
    if arr.shape != (n, 2):
        raise ValueError(f"{what}: size must be (width, height) or shape ({n}, 2), got {arr.shape}")
    if not (arr > 0).all():
        raise ValueError(f"{what}: width and height must be positive")
    return arr


def keypoint_matrix(
    points: pd.DataFrame,
    frames: np.ndarray,
    size: tuple[float, float],
    *,
    columns: Sequence[tuple] | None = None,
    source: str = "keypoints",
) -> tuple[np.ndarray, list[tuple]]:
    """Long keypoint table -> one row per frame of normalised (x/W, y/H) for every (agent, keypoint).

    Parameters
    ----------
    points
        Rows with ``frame``, ``agent``, ``keypoint``, ``x``, ``y`` (pixels) and optionally
        ``visible``; the heatmaps and the keypoints_gt contracts both fit.
    frames
        Frame numbers of the output rows, in order; a frame without rows gives NaN.
    size
        ``(width, height)`` of the video in pixels.
    columns
        ``(agent, keypoint)`` pairs to output, in order (e.g. to align videos); default all
        pairs of ``points``, sorted.
    source
        Name used in error messages.

    Returns
    -------
    matrix : numpy.ndarray
        ``(len(frames), 2 * len(columns))`` float64, x and y of each pair side by side; NaN
        where the point is missing (no row, NaN coordinate, or ``visible`` False).
    columns : list of tuple
        The ``(agent, keypoint)`` pairs, in column order.
    """
    missing = {"frame", "agent", "keypoint", "x", "y"} - set(points.columns)
    if missing:
        raise BkindError(f"{source}: missing columns {sorted(missing)}")
    width, height = _size_array(size, 1, source)[0]
    df = points[["frame", "agent", "keypoint", "x", "y"]].copy()
    df["x"] = df["x"].astype(np.float64) / width
    df["y"] = df["y"].astype(np.float64) / height
    if "visible" in points.columns:
        hidden = ~points["visible"].fillna(False).astype(bool).to_numpy()
        df.loc[hidden, ["x", "y"]] = np.nan
    # a point is missing as a whole when either coordinate is
    either = df["x"].isna() | df["y"].isna()
    df.loc[either, ["x", "y"]] = np.nan
    if df.duplicated(["frame", "agent", "keypoint"]).any():
        row = df[df.duplicated(["frame", "agent", "keypoint"])].iloc[0]
        raise BkindError(
            f"{source}: several rows for frame {int(row.frame)}, agent {row.agent}, "
            f"keypoint {row.keypoint}"
        )
    wide = df.pivot(index="frame", columns=["agent", "keypoint"], values=["x", "y"])
    if columns is None:
        columns = sorted({(a, k) for _, a, k in wide.columns}, key=lambda c: (str(c[0]), str(c[1])))
    columns = [tuple(c) for c in columns]
    # A repeated or agent-less column is a caller's bug (it once made the design matrix hold
    # each keypoint once per frame): refuse it rather than fit on it.
    seen: set[tuple] = set()
    for c in columns:
        if pd.isna(c[0]) or pd.isna(c[1]):
            raise ValueError(f"{source}: input column {c} has no agent or keypoint (NaN)")
        if c in seen:
            raise ValueError(f"{source}: input column {c} appears twice")
        seen.add(c)
    order = [(coord, a, k) for a, k in columns for coord in ("x", "y")]
    wide = wide.reindex(index=np.asarray(frames), columns=pd.MultiIndex.from_tuples(order))
    return wide.to_numpy(dtype=np.float64, copy=True), columns


@dataclass
class AgentMatch:
    """Ground-truth agents of one video matched to its mask slots.

    Attributes
    ----------
    slot_of
        GT agent name (as a string) -> mask slot.
    agreement
        Share of the votes (one per frame and GT agent that could vote, see
        :func:`match_gt_agents`) that went to the agent's matched slot; NaN when no agent voted.
    frames
        Frames with a ground-truth point.
    """

    slot_of: dict[str, int]
    agreement: float
    frames: int


def match_gt_agents(
    gt: pd.DataFrame,
    tracks: pd.DataFrame | None,
    agents: Sequence[int],
    *,
    masks: str | Path | pa.Table | None = None,
    keypoint: str | None = None,
    source: str = "keypoints",
) -> AgentMatch:
    """Match each ground-truth agent to the mask slot that follows it (one global assignment).

    In every frame each GT agent's point (the mean of its visible points, or its ``keypoint``)
    votes for one slot: the slot whose mask centroid is nearest (``tracks``), or the slot whose
    mask contains the point (``masks``; a point on the background does not vote). The
    assignment maximising the votes (Hungarian) wins.

    Parameters
    ----------
    gt
        keypoints_gt rows of one video (``frame``, ``agent``, ``x``, ``y``, optional ``visible``;
        ``keypoint`` when ``keypoint`` is given). Only its frames vote: pass a subset of the
        frames to match on those.
    tracks
        Segment tracks of the same video (``frame``, ``agent``, ``cx``, ``cy``); ``None`` when
        ``masks`` is given.
    agents
        The mask slots.
    masks
        The video's masks (file or table, as :func:`pipeline.masks.iter_masks` reads them), to
        vote by containment instead of by nearest centroid. The point is rounded to the nearest
        pixel and clipped into the image.
    keypoint
        The body part that stands for the animal (e.g. ``"thorax"``); default the mean of all
        its visible points.
    source
        Name used in error messages.

    Returns
    -------
    AgentMatch

    Raises
    ------
    ValueError
        When there are more GT agents than slots, when both or neither of ``tracks`` and
        ``masks`` are given, or when ``gt`` has no ``keypoint`` rows of that name.
    """
    if (tracks is None) == (masks is None):
        raise ValueError(f"{source}: give either the tracks or the masks to match agents to")
    if keypoint is not None and not (gt["keypoint"].astype(str) == keypoint).any():
        raise ValueError(f"{source}: no keypoint {keypoint!r} to match agents by")
    names = sorted({str(a) for a in gt["agent"]})
    if len(names) > len(agents):
        raise ValueError(
            f"{source}: {len(names)} ground-truth agents ({', '.join(names)}) but only "
            f"{len(agents)} mask slots"
        )
    votes, frames = agent_votes(gt, tracks, names, agents, masks=masks, keypoint=keypoint)
    return assign_agents(votes, names, agents, frames)


def agent_votes(
    gt: pd.DataFrame,
    tracks: pd.DataFrame | None,
    names: Sequence[str],
    agents: Sequence[int],
    *,
    masks: str | Path | pa.Table | None = None,
    keypoint: str | None = None,
) -> tuple[np.ndarray, int]:
    """The votes of :func:`match_gt_agents` from some frames, and how many frames voted.

    Every frame votes on its own, so the votes (and frame counts) of the chunks of a video,
    each with all the rows of its frames, add up to those of the whole video: this is how
    the evaluate stage matches an hour-long video a chunk at a time.

    Parameters
    ----------
    gt, tracks, agents, masks, keypoint
        As in :func:`match_gt_agents`, for the same frames.
    names
        The video's GT agent names (as strings, sorted): the rows of the votes.

    Returns
    -------
    votes : numpy.ndarray
        ``(len(names), len(agents))`` vote counts.
    frames : int
        Frames of ``gt`` with a point to vote with.
    """
    pts = gt[np.isfinite(gt["x"]) & np.isfinite(gt["y"])]
    if "visible" in pts:
        pts = pts[pts["visible"].astype(bool)]
    if keypoint is not None:
        pts = pts[pts["keypoint"].astype(str) == keypoint]
    centre = (
        pts.assign(agent=pts["agent"].astype(str))
        .groupby(["frame", "agent"])[["x", "y"]]
        .mean()
        .unstack("agent")
    )
    if masks is None:
        votes = _centroid_votes(centre, list(names), tracks, agents)
    else:
        votes = _mask_votes(centre, list(names), masks, agents)
    return votes, int(len(centre))


def assign_agents(
    votes: np.ndarray, names: Sequence[str], agents: Sequence[int], frames: int
) -> AgentMatch:
    """The GT agent -> slot assignment maximising the ``votes`` of :func:`agent_votes`."""
    from scipy.optimize import linear_sum_assignment

    voted = votes.sum()
    rows, cols = linear_sum_assignment(-votes)
    slot_of = {names[r]: int(agents[c]) for r, c in zip(rows, cols, strict=True)}
    agreement = float(votes[rows, cols].sum() / voted) if voted else math.nan
    return AgentMatch(slot_of, agreement, int(frames))


def _centroid_votes(
    centre: pd.DataFrame, names: list[str], tracks: pd.DataFrame, agents: Sequence[int]
) -> np.ndarray:
    """``(len(names), len(agents))`` votes: per frame, the slot of the nearest mask centroid."""
    slots = _track_table(tracks, centre.index.to_numpy(), agents, ("cx", "cy"), "tracks")
    slots = slots.reshape(len(centre), len(agents), 2)
    votes = np.zeros((len(names), len(agents)))
    for gi, name in enumerate(names):
        if ("x", name) not in centre:
            continue
        g = centre[[("x", name), ("y", name)]].to_numpy()
        d = np.linalg.norm(slots - g[:, None, :], axis=-1)
        ok = np.isfinite(g).all(1) & np.isfinite(d).any(1)
        best = np.nanargmin(np.where(np.isfinite(d[ok]), d[ok], np.inf), axis=1)
        np.add.at(votes[gi], best, 1)
    return votes


def _mask_votes(
    centre: pd.DataFrame, names: list[str], masks: str | Path | pa.Table, agents: Sequence[int]
) -> np.ndarray:
    """``(len(names), len(agents))`` votes: per frame, the slot whose mask contains the point."""
    column = {int(a): i for i, a in enumerate(agents)}
    x = centre["x"].reindex(columns=names).to_numpy(dtype=np.float64)
    y = centre["y"].reindex(columns=names).to_numpy(dtype=np.float64)
    row_of = {int(f): i for i, f in enumerate(centre.index)}
    votes = np.zeros((len(names), len(agents)))
    for frame, labels in iter_masks(masks):
        i = row_of.get(frame)
        if i is None:
            continue
        for gi in np.flatnonzero(np.isfinite(x[i]) & np.isfinite(y[i])):
            # Clipped rather than dropped: a point just outside the image still shows which
            # mask it belongs to at the border.
            xi = int(np.clip(np.rint(x[i, gi]), 0, labels.shape[1] - 1))
            yi = int(np.clip(np.rint(y[i, gi]), 0, labels.shape[0] - 1))
            slot = int(labels[yi, xi])
            if slot in column:
                votes[gi, column[slot]] += 1
    return votes


def _track_table(tracks: pd.DataFrame, frames: np.ndarray, agents: Sequence[int], cols, source):
    missing = {"frame", "agent", *cols} - set(tracks.columns)
    if missing:
        raise ValueError(f"{source}: missing columns {sorted(missing)}")
    if tracks.duplicated(["frame", "agent"]).any():
        row = tracks[tracks.duplicated(["frame", "agent"])].iloc[0]
        raise ValueError(f"{source}: several rows for frame {int(row.frame)}, agent {row.agent}")
    wide = tracks.pivot(index="frame", columns="agent", values=list(cols))
    order = pd.MultiIndex.from_tuples([(c, a) for a in agents for c in cols])
    return wide.reindex(index=np.asarray(frames), columns=order).to_numpy(
        dtype=np.float64, copy=True
    )


def mask_centroid_inputs(
    tracks: pd.DataFrame,
    frames: np.ndarray,
    size: tuple[float, float],
    agents: Sequence[int],
    *,
    source: str = "tracks",
) -> tuple[np.ndarray, list[str]]:
    """Mask-centroid baseline inputs: ``(cx/W, cy/H)`` per agent.

    Parameters
    ----------
    tracks
        Segment tracks of one video (contract columns ``frame``, ``agent``, ``cx``, ``cy``).
    frames
        Frame numbers of the output rows; an agent without a row in a frame gives NaN.
    size
        ``(width, height)`` of the video.
    agents
        Agent slots to output, in order (all videos must use the same list).
    source
        Name used in error messages.

    Returns
    -------
    matrix : numpy.ndarray
        ``(len(frames), 2 * len(agents))``.
    names : list of str
        Column names (``a1_cx`` ...).
    """
    width, height = _size_array(size, 1, source)[0]
    m = _track_table(tracks, frames, agents, ("cx", "cy"), source)
    m[:, 0::2] /= width
    m[:, 1::2] /= height
    return m, [f"a{a}_{c}" for a in agents for c in ("cx", "cy")]


def mask_ellipse_inputs(
    tracks: pd.DataFrame,
    frames: np.ndarray,
    size: tuple[float, float],
    agents: Sequence[int],
    *,
    angle_unit: str = "radians",
    source: str = "tracks",
) -> tuple[np.ndarray, list[str]]:
    """Mask-ellipse baseline inputs per agent: centroid, ``cos 2θ``, ``sin 2θ``, axis lengths.

    Parameters
    ----------
    tracks
        Segment tracks of one video (``frame``, ``agent``, ``cx``, ``cy``, ``angle``,
        ``major``, ``minor``).
    frames, size, agents, source
        As in :func:`mask_centroid_inputs`.
    angle_unit
        ``"radians"`` or ``"degrees"``: the unit of the tracks' ``angle`` column.

    Returns
    -------
    matrix : numpy.ndarray
        ``(len(frames), 6 * len(agents))``: per agent cx/W, cy/H, cos 2θ, sin 2θ,
        major/D, minor/D with D = max(W, H).
    names : list of str
        Column names.
    """
    if angle_unit not in ("radians", "degrees"):
        raise ValueError(f"angle_unit must be 'radians' or 'degrees', got {angle_unit!r}")
    width, height = _size_array(size, 1, source)[0]
    m = _track_table(tracks, frames, agents, ("cx", "cy", "angle", "major", "minor"), source)
    m = m.reshape(len(m), len(agents), 5)
    theta = np.deg2rad(m[..., 2]) if angle_unit == "degrees" else m[..., 2]
    diag = max(width, height)
    out = np.stack(
        [
            m[..., 0] / width,
            m[..., 1] / height,
            np.cos(2 * theta),
            np.sin(2 * theta),
            m[..., 3] / diag,
            m[..., 4] / diag,
        ],
        axis=-1,
    ).reshape(len(m), -1)
    names = [
        f"a{a}_{c}"
        for a in agents
        for c in ("cx", "cy", "cos2theta", "sin2theta", "major", "minor")
    ]
    return out, names


@dataclass
class RegressionResult:
    """Scores of one keypoint regression on the test frames.

    Attributes
    ----------
    pct_mse
        100 x mean squared error in normalised coordinates (module docstring).
    pixel_error
        Mean Euclidean error in pixels.
    per_part
        One row per body part: ``keypoint``, ``pct_mse``, ``pixel_error``, ``n_points``.
    n_points
        Number of scored (frame, GT point) pairs.
    n_train, n_test
        Frames used (all inputs finite) in the fit and the score.
    dropped_train, dropped_test
        Frames left out because some input was not finite.
    predictions
        ``(n_test_frames, 2 * n_points_per_frame)`` predicted normalised coordinates (NaN for
        dropped frames); ``None`` when the test frames were scored in chunks
        (:class:`KeypointRegression`).
    """

    pct_mse: float
    pixel_error: float
    per_part: pd.DataFrame
    n_points: int
    n_train: int
    n_test: int
    dropped_train: int
    dropped_test: int
    predictions: np.ndarray | None

    def as_rows(self, name: str, split: str = "test") -> list[tuple]:
        """Rows ``(split, metric, behaviour, seed, value)`` for ``metrics.parquet``.

        The input set's name goes into the metric (``pct_mse/<name>``); per-part rows put
        the body part into the ``behaviour`` column (the contract's only free text column).
        """
        rows: list[tuple] = [
            (split, f"pct_mse/{name}", None, None, self.pct_mse),
            (split, f"pixel_error/{name}", None, None, self.pixel_error),
            (split, f"regression_points/{name}", None, None, float(self.n_points)),
            (split, f"regression_dropped_frames/{name}", None, None, float(self.dropped_test)),
        ]
        for part in self.per_part.itertuples():
            rows.append((split, f"pct_mse_part/{name}", str(part.keypoint), None, part.pct_mse))
            rows.append(
                (split, f"pixel_error_part/{name}", str(part.keypoint), None, part.pixel_error)
            )
        return rows


def _point_valid(y: np.ndarray) -> np.ndarray:
    """``(n, P)`` bool: both coordinates of point p are finite."""
    return np.isfinite(y[:, 0::2]) & np.isfinite(y[:, 1::2])


def keypoint_regression(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    size_test: tuple[float, float] | np.ndarray,
    parts: Sequence[str],
    *,
    name: str = "inputs",
) -> RegressionResult:
    """Fit the bias-free linear regression on train frames and score it on test frames.

    Parameters
    ----------
    x_train, x_test
        ``(n, F)`` inputs (normalised); rows with any non-finite value are dropped.
    y_train, y_test
        ``(n, 2P)`` normalised GT coordinates, x and y of each point side by side; NaN for a
        missing point.
    size_test
        ``(width, height)`` in pixels, or an ``(n_test, 2)`` array when the test frames come
        from videos of different sizes; used for the pixel error.
    parts
        Body part name of each of the ``P`` points (repeated over agents).
    name
        Name of the input set, used in log messages.

    Returns
    -------
    RegressionResult
        With the test predictions (:class:`KeypointRegression` scores test frames a chunk at
        a time instead, for long videos).
    """
    x_test, y_test = np.asarray(x_test, float), np.asarray(y_test, float)
    reg = KeypointRegression(x_train, y_train, parts, name=name)
    reg.check_test(x_test, y_test)
    size = _size_array(size_test, len(x_test), name)
    return reg.result(predictions=reg.score(x_test, y_test, size))


class KeypointRegression:
    """The regression of :func:`keypoint_regression`, fitted on train frames, scored in chunks.

    The fit needs all train frames at once (one least-squares solve per output pattern); the
    score is a sum over test frames, so :meth:`score` takes the test frames a chunk at a time
    and keeps only sums and counts: memory does not grow with the test videos. Scored in one
    chunk, every figure is the bit-identical figure of :func:`keypoint_regression`; over
    several chunks the per-chunk sums are added, which can change the last digit of a float
    (a relative difference of about 1e-16).

    Parameters
    ----------
    x_train, y_train, parts, name
        As in :func:`keypoint_regression`.
    """

    def __init__(
        self,
        x_train: np.ndarray,
        y_train: np.ndarray,
        parts: Sequence[str],
        *,
        name: str = "inputs",
    ):
        x_train, y_train = np.asarray(x_train, float), np.asarray(y_train, float)
        n_points = y_train.shape[1] // 2
        if y_train.shape[1] != 2 * n_points:
            raise ValueError(f"{name}: targets must have the same even number of columns")
        if len(x_train) != len(y_train):
            raise ValueError(f"{name}: inputs and targets have different numbers of frames")
        if len(parts) != n_points:
            raise ValueError(f"{name}: {len(parts)} part names for {n_points} points")
        self.name = name
        self.parts = list(parts)
        self._width = x_train.shape[1]
        self._targets = y_train.shape[1]
        ok_train = np.isfinite(x_train).all(axis=1)
        self.n_train = int(ok_train.sum())
        self.dropped_train = int((~ok_train).sum())
        valid_train = _point_valid(y_train) & ok_train[:, None]
        # Points missing in the same train frames share one multi-output fit.
        patterns: dict[bytes, list[int]] = {}
        for p in range(n_points):
            patterns.setdefault(np.packbits(valid_train[:, p]).tobytes(), []).append(p)
        self._models: list[tuple[np.ndarray, LinearRegression]] = []
        unfitted = []
        for points in patterns.values():
            rows = valid_train[:, points[0]]
            if not rows.any():
                unfitted.extend(points)
                continue
            cols = np.ravel([[2 * p, 2 * p + 1] for p in points])
            model = LinearRegression(fit_intercept=False).fit(x_train[rows], y_train[rows][:, cols])
            self._models.append((cols, model))
        if unfitted:
            warnings.warn(
                f"{name}: no train frame has ground truth (and all inputs) for "
                f"{sorted({parts[p] for p in unfitted})}; those points are not scored",
                stacklevel=3,
            )
        part_arr = np.asarray(parts, dtype=object)
        self._part_masks = {part: part_arr == part for part in dict.fromkeys(parts)}
        # Running sums over the scored test chunks: squared error, pixel error, points; per
        # part and (key None) over all points.
        self._sums: dict[str | None, list] = {k: [0.0, 0.0, 0] for k in (None, *self._part_masks)}
        self.n_test = 0
        self.dropped_test = 0

    def check_test(self, x_test: np.ndarray, y_test: np.ndarray) -> None:
        """Raise ``ValueError`` when test inputs or targets do not fit the train ones."""
        if y_test.shape[1] != self._targets:
            raise ValueError(f"{self.name}: targets must have the same even number of columns")
        if x_test.shape[1] != self._width:
            raise ValueError(f"{self.name}: train and test inputs have different widths")
        if len(x_test) != len(y_test):
            raise ValueError(f"{self.name}: inputs and targets have different numbers of frames")

    def score(self, x_test: np.ndarray, y_test: np.ndarray, size: np.ndarray) -> np.ndarray:
        """Add one chunk of test frames to the score; its predictions.

        Parameters
        ----------
        x_test, y_test
            ``(n, F)`` inputs and ``(n, 2P)`` targets of the chunk, as in
            :func:`keypoint_regression`.
        size
            ``(n, 2)`` width and height in pixels of each frame's video.

        Returns
        -------
        numpy.ndarray
            ``(n, 2P)`` predicted normalised coordinates (NaN for frames with missing inputs).
        """
        x_test, y_test = np.asarray(x_test, float), np.asarray(y_test, float)
        self.check_test(x_test, y_test)
        ok_test = np.isfinite(x_test).all(axis=1)
        self.n_test += int(ok_test.sum())
        self.dropped_test += int((~ok_test).sum())
        pred = np.full_like(y_test, np.nan)
        if ok_test.any():
            for cols, model in self._models:
                pred[np.ix_(ok_test, cols)] = model.predict(x_test[ok_test])
        valid = _point_valid(y_test) & _point_valid(pred)
        dx = pred[:, 0::2] - y_test[:, 0::2]
        dy = pred[:, 1::2] - y_test[:, 1::2]
        sq = np.where(valid, (dx**2 + dy**2) / 2.0, 0.0)
        px = np.where(valid, np.hypot(dx * size[:, :1], dy * size[:, 1:]), 0.0)
        for key, sums in self._sums.items():
            mask = valid if key is None else valid & self._part_masks[key][None, :]
            n = int(mask.sum())
            if n:
                sums[0] += float(sq[mask].sum())
                sums[1] += float(px[mask].sum())
                sums[2] += n
        return pred

    def result(self, predictions: np.ndarray | None = None) -> RegressionResult:
        """The scores over every chunk given to :meth:`score` so far.

        ``predictions``: stored in the result as they are (``None`` when not kept).
        """
        if self.dropped_train or self.dropped_test:
            logger.info(
                "%s: %d train and %d test frames have missing inputs and are not used",
                self.name,
                self.dropped_train,
                self.dropped_test,
            )

        def scores(key: str | None) -> tuple[float, float, int]:
            sq, px, n = self._sums[key]
            if n == 0:
                return math.nan, math.nan, 0
            return 100.0 * sq / n, px / n, n

        pct, pix, n = scores(None)
        part_rows = [(part, *scores(part)) for part in self._part_masks]
        per_part = pd.DataFrame(
            part_rows, columns=["keypoint", "pct_mse", "pixel_error", "n_points"]
        )
        logger.info("%s: %%-MSE %.4f, %.2f px over %d points", self.name, pct, pix, n)
        return RegressionResult(
            pct_mse=pct,
            pixel_error=pix,
            per_part=per_part,
            n_points=n,
            n_train=self.n_train,
            n_test=self.n_test,
            dropped_train=self.dropped_train,
            dropped_test=self.dropped_test,
            predictions=predictions,
        )
