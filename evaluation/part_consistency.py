r"""Body-part consistency: does each discovered keypoint stay on one body part of its animal?

Discovered keypoints have no names, so a regression score alone does not say whether keypoint
:math:`k` marks the same place on the animal from frame to frame. This measure compares each
keypoint with ground-truth body parts ("nodes", e.g. SLEAP's head, thorax, ...).

For a discovered keypoint :math:`(a, k)` with positions :math:`p_t` (pixels) and the frames
:math:`T` in which :math:`p_t` and at least one candidate node exist:

* candidates: the nodes :math:`g_{t,b,j}` of the keypoint's own GT agent :math:`b = a` when
  the keypoints are per agent, or of every GT agent :math:`b` when they are whole-frame
  keypoints (B-KinD: one set for all animals);
* nearest node :math:`(b_t, n_t) = \arg\min_{b,j} \lVert p_t - g_{t,b,j} \rVert`;
* ``node``: the modal node :math:`m`, the most frequent :math:`n_t` (the lowest node index on
  a tie);
* ``share``: :math:`|\{t \in T : n_t = m\}| / |T|`, 1 for a keypoint that is always nearest
  to the same body part;
* ``median_px``: the median over :math:`T` of the nearest distance;
* ``spread_px``: :math:`\sqrt{\operatorname{Var}(u) + \operatorname{Var}(v)}`, with
  :math:`(u_t, v_t)` the point :math:`p_t` in the body frame of GT agent :math:`b_t` (origin
  at its ``origin`` node, :math:`u` axis towards its ``front`` node); frames where either of
  those nodes is missing are left out of the variances. A keypoint fixed on the body has a
  small spread even while the animal moves and turns.

Per-agent keypoints are compared with their own agent only, so the slots of the keypoints
and of the ground truth must already be matched (e.g. GT ordered by mask slot with
:func:`evaluation.regression.match_gt_agents`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd


def point_array(table: pd.DataFrame, n: int, agents: Sequence, keypoints: Sequence) -> np.ndarray:
    """Long point table -> ``(n, len(agents), len(keypoints), 2)`` pixel array, NaN where missing.

    Parameters
    ----------
    table
        Rows with ``frame`` (0 .. n-1), ``agent``, ``keypoint``, ``x``, ``y``: a heatmaps or a
        keypoints_gt table.
    n
        Number of frames.
    agents, keypoints
        The agents and keypoints to keep, in output order; rows of others are ignored.

    Returns
    -------
    numpy.ndarray
        float64; ``[..., 0]`` is x, ``[..., 1]`` is y.
    """
    arr = np.full((n, len(agents), len(keypoints), 2), np.nan)
    agent_index = {a: i for i, a in enumerate(agents)}
    keypoint_index = {k: i for i, k in enumerate(keypoints)}
    t = table[table["agent"].isin(agents) & table["keypoint"].isin(keypoints)]
    f = t["frame"].to_numpy()
    a = t["agent"].map(agent_index).to_numpy()
    k = t["keypoint"].map(keypoint_index).to_numpy()
    arr[f, a, k, 0] = t["x"]
    arr[f, a, k, 1] = t["y"]
    return arr


def part_consistency(
    kp: np.ndarray,
    gt: np.ndarray,
    nodes: Sequence[str],
    *,
    origin: str = "thorax",
    front: str = "head",
) -> pd.DataFrame:
    """Per discovered keypoint: its modal nearest GT node, that node's share, its spread.

    Parameters
    ----------
    kp
        ``(n, A, K, 2)`` discovered keypoints in pixels, NaN where missing: ``A`` equal to the
        number of GT agents (per-agent keypoints, agent ``a`` compared with GT agent ``a``) or
        ``A = 1`` (whole-frame keypoints, compared with the nearest node of any GT agent).
    gt
        ``(n, G, J, 2)`` ground-truth nodes in pixels over the same frames, NaN where missing.
    nodes
        Names of the ``J`` nodes.
    origin, front
        Nodes that define the body frame of the spread (module docstring).

    Returns
    -------
    pandas.DataFrame
        One row per keypoint with at least one frame to compare: ``agent`` (1 .. A for
        per-agent keypoints, 0 for whole-frame ones), ``keypoint`` (index), ``node``, ``share``,
        ``median_px``, ``spread_px``. A keypoint that is never compared has no row.

    Raises
    ------
    ValueError
        When the shapes do not fit or ``origin`` / ``front`` is not a node.
    """
    n, n_agents, n_kp, _ = kp.shape
    if gt.shape[0] != n or gt.shape[2] != len(nodes) or gt.shape[3] != 2 or kp.shape[3] != 2:
        raise ValueError(
            f"keypoints {kp.shape} and ground truth {gt.shape} ({len(nodes)} nodes) do not fit"
        )
    whole_frame = n_agents == 1
    if not whole_frame and n_agents != gt.shape[1]:
        raise ValueError(
            f"{n_agents} keypoint agents for {gt.shape[1]} ground-truth agents: per-agent "
            "keypoints need one GT agent each, whole-frame keypoints have one agent"
        )
    front_j, origin_j = list(nodes).index(front), list(nodes).index(origin)
    rows = []
    for a in range(n_agents):
        cand = gt if whole_frame else gt[:, a][:, None]  # (n, G or 1, J, 2)
        for k in range(n_kp):
            p = kp[:, a, k]
            d = np.linalg.norm(cand - p[:, None, None], axis=-1)
            d = np.where(np.isfinite(d), d, np.inf).reshape(n, -1)
            ok = np.isfinite(p).all(-1) & (d.min(-1) < np.inf)
            if not ok.any():
                continue
            best = d[ok].argmin(-1)
            agent = best // len(nodes) if whole_frame else np.full(len(best), a)
            node = best % len(nodes)
            vals, cnt = np.unique(node, return_counts=True)
            mode = vals[cnt.argmax()]
            g = gt[ok][np.arange(ok.sum()), agent]  # the GT agent of each frame's nearest node
            v = g[:, front_j] - g[:, origin_j]
            ang = np.arctan2(v[:, 1], v[:, 0])
            rel = p[ok] - g[:, origin_j]
            u = np.cos(ang) * rel[:, 0] + np.sin(ang) * rel[:, 1]
            w = -np.sin(ang) * rel[:, 0] + np.cos(ang) * rel[:, 1]
            rows.append(
                (
                    0 if whole_frame else a + 1,
                    k,
                    nodes[mode],
                    cnt.max() / len(node),
                    float(np.median(d[ok].min(-1))),
                    float(np.sqrt(np.nanvar(u) + np.nanvar(w))),
                )
            )
    return pd.DataFrame(
        rows, columns=["agent", "keypoint", "node", "share", "median_px", "spread_px"]
    )
