"""The ``evaluate`` stage: classification metrics, keypoint regression and the HTML report.

A global stage. What it scores depends on what the project provides:

* **behaviour classification** (test videos with ``labels``): per-behaviour AP and F1, MAP and
  macro F1 per seed and their mean +- std over seeds (:mod:`evaluation.metrics`), computed
  over all frames of all labelled test videos together;
* **keypoint regression** (train *and* test videos with ``keypoints_gt``): the bias-free
  linear regression of :mod:`evaluation.regression` from four input sets, each fitted on the
  train videos' frames and scored on the test videos' frames:
  ``keypoints`` (the discovered keypoints of all agents), ``mask_centroid``,
  ``mask_ellipse`` and ``keypoints+centroid``;
* the report also shows stills of the discovered keypoints on test frames and the discovery
  loss curve.

Whatever is missing is skipped and said so in the report (and the log), never scored as 0.

Outputs (``<workdir>/evaluate/``): ``metrics.parquet`` (split, metric, behaviour, seed,
value; see :func:`evaluation.metrics.score_seeds` and
:meth:`evaluation.regression.RegressionResult.as_rows` for the metric names),
``report.html`` (self-contained), ``figures/<name>.png``, and ``bouts.parquet`` /
``bouts.csv`` (video_id, behaviour, start, stop (one past the last frame), mean_probability:
the bouts of every video's post-processed predictions of the first seed, as BORIS and SimBA
users import them; empty without predictions). Bout-level scores (``bout_F1`` per behaviour
and ``bout_F1_macro``, with mean and std over seeds; :mod:`evaluation.bouts`) are rows of
``metrics.parquet``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.errors import BkindError
from pipeline.stage import Artifact, Stage

logger = logging.getLogger(__name__)

METRICS_SCHEMA = pa.schema(
    [
        ("split", pa.string()),
        ("metric", pa.string()),
        ("behaviour", pa.string()),
        ("seed", pa.int32()),
        ("value", pa.float64()),
    ]
)


BOUTS_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("behaviour", pa.string()),
        ("start", pa.int64()),
        ("stop", pa.int64()),
        ("mean_probability", pa.float64()),
    ]
)


@dataclass(frozen=True)
class EvaluateConfig:
    """Settings of the ``evaluate`` stage.

    Attributes
    ----------
    regression
        Run the keypoint regression when the project has ground-truth keypoints.
    stills
        Number of test frames drawn with their discovered keypoints in the report.
    smooth
        Average the behaviour probabilities over this many frames (centred) before anything
        is scored or drawn; 1: as predicted.
    min_bout
        After the per-frame decision, a bout shorter than this many frames takes the
        behaviour of the bout before it (single-label); 1: none.
    title
        Title of the report (default: the project file's name).
    keypoints
        Score the discovered keypoints (regression, stills, loss curve). ``False`` drops the
        ``discover`` and ``heatmaps`` upstreams, e.g. for a run on ground-truth keypoints.
    match_agents
        Before the regression, match each video's ground-truth agents to its mask slots
        (:func:`evaluation.regression.match_gt_agents`) and renumber the slots (masks and
        keypoints) in the ground truth's agent order. Mask slots are numbered per video, so
        without this a regression fitted on one video's slot order is applied to another's;
        and with it, each input slot holds the same animal (or role) in every video, which
        matters when the animals differ (a male and a female fly). ``False``: the slots as
        they are.
    """

    regression: bool = True
    keypoints: bool = True
    match_agents: bool = True
    stills: int = 4
    smooth: int = 1
    min_bout: int = 1
    title: str | None = None

    def validate(self) -> None:
        """Window lengths are frame counts."""
        if self.smooth < 1 or self.min_bout < 1:
            raise ValueError(
                f"smooth and min_bout must be >= 1 frame, got {self.smooth}, {self.min_bout}"
            )


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    # The video is read for the stills and its frame size; the hash cache makes this cheap.
    return [p for p in (video.path, video.labels, video.keypoints_gt) if p is not None]


def _needs(config: EvaluateConfig, project: Project) -> tuple[str, ...]:
    # Without behaviour labels there is nothing to classify; without keypoint scoring
    # (e.g. a run on ground-truth keypoints) discovery is not needed.
    ups = ("segment",)
    if config.keypoints:
        ups += ("heatmaps", "discover")
    if any(v.labels is not None for v in project.videos):
        ups += ("classify",)
    return ups


STAGE = Stage(
    name="evaluate",
    upstream=("segment", "heatmaps", "discover", "classify"),
    per_video=False,
    config=EvaluateConfig,
    artifacts=(
        Artifact("metrics", METRICS_SCHEMA, per_video=False),
        Artifact("report", None, per_video=False, filename="report.html"),
        Artifact("bouts", BOUTS_SCHEMA, per_video=False),
        Artifact("bouts_csv", None, per_video=False, filename="bouts.csv"),
    ),
    run="stages.evaluate:run",
    code=(
        "stages.evaluate",
        "classifiers.validation",
        "evaluation.bouts",
        "evaluation.metrics",
        "evaluation.regression",
        "evaluation.report",
        "pipeline.keypoints_gt",
        "pipeline.labels",
    ),
    inputs=_inputs,
    needs=_needs,
    description="MAP / F1 of the classifier, keypoint-regression %-MSE, HTML report",
)

AGENT_COLORS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180))


def _thresholds(ctx, behaviours: list[str]) -> dict[int, object]:
    """seed -> per-behaviour thresholds chosen by classify on its validation share (or {})."""
    import numpy as np

    df = ctx.read_frame("classify", "thresholds")
    out = {}
    for seed, g in df.groupby("seed"):
        by_name = dict(zip(g["behaviour"], g["threshold"], strict=True))
        if set(by_name) != set(behaviours):
            raise BkindError(
                f"{ctx.upstream_path('classify', 'thresholds')}: behaviours differ from the "
                "classify tables' (re-run classify)"
            )
        out[int(seed)] = np.array([by_name[b] for b in behaviours])
    return out


def _classification(ctx, notes: list[str]):
    """Metric rows, figure data and bouts of the classifier's predictions.

    Every video's predictions are post-processed (``smooth``; then, single-label, the
    classify stage's validation thresholds and ``min_bout``) and cut into bouts; the labelled
    test videos are scored.
    """
    import numpy as np
    import pandas as pd

    from classifiers.validation import decide
    from evaluation.bouts import BOUT_COLUMNS, bout_scores, bouts_frame, drop_short_bouts, smooth
    from evaluation.metrics import confusion, mean_std, metrics_frame, pr_curve, score_seeds
    from evaluation.report import Ethogram
    from pipeline.labels import OTHER, RESERVED, labels_to_targets, read_labels

    cfg = ctx.config
    multilabel = ctx.upstream_config("classify").multilabel
    behaviours, seeds, thresholds, other = None, None, {}, None
    truth, probs, decisions, ethograms, bouts = [], {}, {}, [], []
    for v in ctx.videos:
        df = ctx.read_frame("classify", "", v.id)
        beh = [c for c in df.columns if c not in RESERVED]
        s = sorted(int(x) for x in df["seed"].unique())
        if behaviours is None:
            behaviours, seeds = beh, s
            other = behaviours.index(OTHER) if OTHER in behaviours else None
            thresholds = {} if multilabel else _thresholds(ctx, behaviours)
        elif beh != behaviours or s != seeds:
            raise BkindError(
                f"{ctx.upstream_path('classify', '', v.id)}: behaviours or seeds differ from "
                "the other videos' (re-run classify)"
            )
        by_seed = {k: g.sort_values("frame") for k, g in df.groupby("seed")}
        frames = by_seed[seeds[0]]["frame"].to_numpy()
        post, hard = {}, {}
        for k in seeds:
            if not np.array_equal(by_seed[k]["frame"].to_numpy(), frames):
                raise BkindError(f"classify table of {v.id}: seeds cover different frames")
            post[k] = smooth(by_seed[k][behaviours].to_numpy(np.float64), cfg.smooth)
            if not multilabel:
                hard[k] = drop_short_bouts(decide(post[k], thresholds.get(k), other), cfg.min_bout)
        if not multilabel:
            bouts.append(bouts_frame(v.id, frames, hard[seeds[0]], post[seeds[0]], behaviours))
        if v.split != "test":
            continue
        labels = read_labels(v)
        if labels is None:
            notes.append(f"test video {v.id} has no labels: its predictions are not scored")
            continue
        y = labels_to_targets(
            labels, frames, behaviours, multilabel=multilabel, source=str(v.labels)
        )
        truth.append(y)
        for k in seeds:
            probs.setdefault(k, []).append(post[k])
            if not multilabel:
                decisions.setdefault(k, []).append(hard[k])
        pred = hard[seeds[0]] if not multilabel else post[seeds[0]].argmax(axis=1)
        ethograms.append(Ethogram(v.id, frames, y.argmax(axis=1) if multilabel else y, pred))
    bouts_df = (
        pd.concat(bouts, ignore_index=True) if bouts else pd.DataFrame(columns=list(BOUT_COLUMNS))
    )
    if not truth:
        notes.append("no test video has labels: behaviour classification is not scored")
        return [], {}, bouts_df
    y_all = np.concatenate(truth)
    p_all = {k: np.concatenate(p) for k, p in probs.items()}
    d_all = {k: np.concatenate(d) for k, d in decisions.items()} or None
    rows = score_seeds(
        y_all, p_all, behaviours, split="test", multilabel=multilabel, decisions=d_all
    )
    figures: dict = {}
    if not multilabel:
        bout_rows, per_seed = [], {}
        for k in seeds:
            scores = bout_scores(list(zip(truth, decisions[k], strict=True)), behaviours, OTHER)
            if k == seeds[0]:
                figures["bout_scores"] = scores
            for b, f1 in zip(scores["behaviour"], scores["F1"], strict=True):
                bout_rows.append(("test", "bout_F1", b, k, float(f1)))
                per_seed.setdefault(b, []).append(float(f1))
            macro = scores["F1"].dropna()
            value = float(macro.mean()) if len(macro) else float("nan")
            bout_rows.append(("test", "bout_F1_macro", None, k, value))
            per_seed.setdefault(None, []).append(value)
        for b, values in per_seed.items():
            mean, std = mean_std(values)
            name = "bout_F1_macro" if b is None else "bout_F1"
            bout_rows += [
                ("test", f"{name}_mean", b, None, mean),
                ("test", f"{name}_std", b, None, std),
            ]
        rows = pd.concat([rows, metrics_frame(bout_rows)], ignore_index=True)
    first = p_all[seeds[0]]
    figures.update(
        {
            "behaviours": behaviours,
            "figure_seed": seeds[0],
            "pr_curves": {
                b: c for b in behaviours if (c := pr_curve(y_all, first, behaviours, b)) is not None
            },
            "confusion": confusion(y_all, first, behaviours),
            "ethograms": ethograms,
            "decision": _decision_text(cfg, bool(thresholds), multilabel),
        }
    )
    logger.info("evaluate: %d labelled test frames, seeds %s", len(y_all), seeds)
    return rows, figures, bouts_df


def _decision_text(cfg, thresholds: bool, multilabel: bool) -> str:
    """How the hard predictions (F1, bouts, ethogram) were made, in words for the report."""
    if multilabel:
        parts = ["every behaviour with probability >= 0.5"]
    elif thresholds:
        parts = [
            "the behaviour furthest above its threshold (chosen on classify's validation share)"
        ]
    else:
        parts = ["the most probable behaviour (argmax)"]
    if cfg.smooth > 1:
        parts.insert(0, f"probabilities averaged over {cfg.smooth} frames")
    if cfg.min_bout > 1 and not multilabel:
        parts.append(f"bouts shorter than {cfg.min_bout} frames merged into the bout before")
    return "; ".join(parts)


def _frame_size(v: VideoSpec) -> tuple[int, int]:
    from pipeline.video import probe

    info = probe(v.source, v.fps)
    return info.width, info.height


def _within_video(gt, tracks, v: VideoSpec, notes: list[str]):
    """The ground-truth rows of frames the video has (one tracks row per frame and agent).

    Rows past the video's last frame have no masks or keypoints to compare with: they are
    dropped and said so, not counted as frames where an agent was not found.
    """
    n = int(tracks["frame"].max()) + 1 if len(tracks) else 0
    beyond = gt["frame"] >= n
    if beyond.any():
        frames = gt.loc[beyond, "frame"]
        notes.append(
            f"{v.keypoints_gt}: {frames.nunique()} ground-truth frame(s) of video {v.id!r} "
            f"({int(frames.min())}..{int(frames.max())}) lie beyond its last frame {n - 1}: "
            "not scored"
        )
    return gt[~beyond]


def _visible(gt):
    ok = gt["x"].notna() & gt["y"].notna()
    if "visible" in gt.columns:
        ok &= gt["visible"].fillna(False).astype(bool)
    return gt[ok]


def _gt_problem(gt_videos: list[VideoSpec], gts: dict, notes: list[str]) -> str | None:
    """Why the ground truth cannot score a regression (None if it can); notes a mismatch.

    Without a visible point on one side, or with no keypoint name that train and test share,
    every score would be NaN "over 0 points".
    """
    names: dict[str, set[str]] = {}
    for split in ("train", "test"):
        vids = [v for v in gt_videos if v.split == split]
        seen = [_visible(gts[v.id]) for v in vids]
        if not any(len(t) for t in seen):
            files = ", ".join(sorted({str(v.keypoints_gt) for v in vids}))
            return f"the {split} ground truth ({files}) has no visible point (all NaN or hidden)"
        names[split] = {str(k) for t in seen for k in t["keypoint"].unique()}
    common = names["train"] & names["test"]
    only_train = sorted(names["train"] - common)
    only_test = sorted(names["test"] - common)
    if not common:
        return (
            f"train and test ground truth share no keypoint name (train: {only_train}, "
            f"test: {only_test})"
        )
    if only_train or only_test:
        notes.append(
            "keypoint names differ between train and test ground truth (only train: "
            f"{only_train}; only test: {only_test}): those points are not scored"
        )
    return None


def _regression(ctx, notes: list[str]) -> list[tuple]:
    """Metric rows of the keypoint regression from each input set."""
    import numpy as np
    import pandas as pd

    from evaluation.regression import (
        keypoint_matrix,
        keypoint_regression,
        mask_centroid_inputs,
        mask_ellipse_inputs,
        match_gt_agents,
    )
    from pipeline.keypoints_gt import read_keypoints_gt

    gt_videos = [v for v in ctx.videos if v.keypoints_gt is not None]
    if not any(v.split == "train" for v in gt_videos) or not any(
        v.split == "test" for v in gt_videos
    ):
        notes.append(
            "keypoint regression needs ground-truth keypoints (keypoints_gt) on train and "
            "test videos: skipped"
        )
        return []
    gts = {v.id: read_keypoints_gt(v.keypoints_gt, v.id) for v in gt_videos}
    agents = list(range(1, ctx.project.agents + 1))
    tracks = {v.id: ctx.read_frame("segment", "tracks", v.id) for v in gt_videos}
    for v in gt_videos:
        gts[v.id] = _within_video(gts[v.id], tracks[v.id], v, notes)
    problem = _gt_problem(gt_videos, gts, notes)
    if problem:
        notes.append(f"keypoint regression skipped: {problem}")
        return []
    names = sorted({str(a) for t in gts.values() for a in t["agent"]})
    renumber: dict[str, dict[int, int]] = {}
    if ctx.config.match_agents and len(names) <= len(agents):
        # Renumber each video's slots in its GT agents' order: input slot k then follows the
        # same animal (GT agent) in every video, and the targets keep their own order.
        for v in gt_videos:
            m = match_gt_agents(gts[v.id], tracks[v.id], agents, source=str(v.keypoints_gt))
            owned = [m.slot_of[g] for g in names if g in m.slot_of]
            order_slots = owned + [a for a in agents if a not in owned]
            renumber[v.id] = {old: new for new, old in enumerate(order_slots, start=1)}
            tracks[v.id] = tracks[v.id].assign(agent=tracks[v.id]["agent"].map(renumber[v.id]))
            order = ", ".join(f"{g} -> slot {s}" for g, s in sorted(m.slot_of.items()))
            notes.append(
                f"{v.id}: ground-truth agents matched to mask slots ({order}; agreement "
                f"{m.agreement:.1%} of {m.frames} frames); the slots are renumbered in the "
                "ground truth's agent order for the regression"
            )
            if m.agreement < 0.9:
                logger.warning(
                    "%s: ground-truth agents follow the mask slots in only %.1f%% of frames "
                    "(identity swaps in the masks?)",
                    v.id,
                    100 * m.agreement,
                )
    elif ctx.config.match_agents:
        notes.append(
            f"ground-truth agents ({len(names)}: {', '.join(names)}) outnumber the "
            f"{len(agents)} mask slots: not matched to slots, so each video's targets keep "
            "their own agent order"
        )
    use_kp = ctx.config.keypoints
    heat = {v.id: ctx.read_frame("heatmaps", "", v.id) for v in gt_videos} if use_kp else {}
    for vid, table in heat.items():
        if vid in renumber:
            # Only mask slots are renumbered: agent 0 (the whole frame, ``masking: none``) is no
            # slot and stays agent 0.
            slots = table["agent"].map(renumber[vid])
            heat[vid] = table.assign(
                agent=slots.fillna(table["agent"]).astype(table["agent"].dtype)
            )

    def pairs(tables):
        # Distinct (agent, keypoint) pairs through pandas, so each is one input column.
        found = pd.concat([t[["agent", "keypoint"]] for t in tables]).drop_duplicates()
        return sorted(
            map(tuple, found.itertuples(index=False)), key=lambda c: (str(c[0]), str(c[1]))
        )

    gt_cols = pairs(gts.values())
    kp_cols = pairs(heat.values()) if use_kp else []
    parts = [str(k) for _, k in gt_cols]
    sets: dict[str, dict[str, list]] = {}
    ys: dict[str, list] = {"train": [], "test": []}
    sizes = []
    for v in gt_videos:
        size = _frame_size(v)
        frames = np.sort(gts[v.id]["frame"].unique())
        src = str(v.keypoints_gt)
        y, _ = keypoint_matrix(gts[v.id], frames, size, columns=gt_cols, source=src)
        ys[v.split].append(y)
        if v.split == "test":
            sizes.append(np.tile(size, (len(frames), 1)))
        tsrc = str(ctx.upstream_path("segment", "tracks", v.id))
        cen, _ = mask_centroid_inputs(tracks[v.id], frames, size, agents, source=tsrc)
        ell, _ = mask_ellipse_inputs(tracks[v.id], frames, size, agents, source=tsrc)
        inputs = [("mask_centroid", cen), ("mask_ellipse", ell)]
        if use_kp:
            kp, _ = keypoint_matrix(
                heat[v.id],
                frames,
                size,
                columns=kp_cols,
                source=str(ctx.upstream_path("heatmaps", "", v.id)),
            )
            inputs = [("keypoints", kp), *inputs, ("keypoints+centroid", np.hstack([kp, cen]))]
        for name, x in inputs:
            sets.setdefault(name, {"train": [], "test": []})[v.split].append(x)
    y_train, y_test = np.concatenate(ys["train"]), np.concatenate(ys["test"])
    size_test = np.concatenate(sizes)
    rows: list[tuple] = []
    dropped: dict[int, list[str]] = {}
    for name, xs in sets.items():
        result = keypoint_regression(
            np.concatenate(xs["train"]),
            y_train,
            np.concatenate(xs["test"]),
            y_test,
            size_test,
            parts,
            name=name,
        )
        rows.extend(result.as_rows(name))
        if result.n_points == 0:
            notes.append(
                f"keypoint regression from {name}: no test point could be scored (no test "
                "frame has both its inputs and a visible ground-truth point)"
            )
        if result.dropped_test:
            dropped.setdefault(result.dropped_test, []).append(name)
    for count, names in dropped.items():
        notes.append(
            f"keypoint regression from {', '.join(names)}: {count} of {len(y_test)} test "
            "frames have missing inputs (an agent not found) and are not scored"
        )
    return rows


def _stills(ctx, n: int) -> list[tuple[str, object]]:
    """Up to ``n`` test frames (spread over the test videos) with the keypoints drawn."""
    import cv2
    import numpy as np
    import pandas as pd

    from pipeline.video import read_frames

    test = [v for v in ctx.videos if v.split == "test"] or list(ctx.videos)
    if n <= 0 or not test:
        return []
    out = []
    per_video = [n // len(test) + (i < n % len(test)) for i in range(len(test))]
    for v, k in zip(test, per_video, strict=True):
        if k == 0:
            continue
        heat = ctx.read_frame("heatmaps", "", v.id)
        finite = pd.Series(np.isfinite(heat["x"]) & np.isfinite(heat["y"]), index=heat["frame"])
        complete = finite.groupby(level=0).all()
        frames = complete.index[complete.to_numpy()].to_numpy()
        if len(frames) == 0:
            frames = np.sort(heat["frame"].unique())
        chosen = frames[np.linspace(0, len(frames) - 1, k).round().astype(int)]
        images = read_frames(v.source, [int(f) for f in chosen])
        for f, img in zip(chosen, images, strict=True):
            img = np.ascontiguousarray(img if img.ndim == 3 else np.stack([img] * 3, axis=-1))
            radius = max(2, round(min(img.shape[:2]) / 80))
            rows = heat[heat["frame"] == f]
            agents = sorted(rows["agent"].unique())
            for r in rows.itertuples():
                if np.isfinite(r.x) and np.isfinite(r.y):
                    color = AGENT_COLORS[agents.index(r.agent) % len(AGENT_COLORS)]
                    cv2.circle(img, (round(r.x), round(r.y)), radius, color, -1, cv2.LINE_AA)
            out.append((f"{v.id}, frame {int(f)}", img))
    return out


def _write_bouts(ctx, bouts) -> None:
    """``bouts.parquet`` and the same rows as ``bouts.csv`` (empty without predictions)."""
    import pandas as pd

    from evaluation.bouts import BOUT_COLUMNS
    from pipeline.store import atomic_path

    if bouts is None:
        bouts = pd.DataFrame(columns=list(BOUT_COLUMNS))
    bouts = bouts.astype(
        {
            "video_id": str,
            "behaviour": str,
            "start": "int64",
            "stop": "int64",
            "mean_probability": "float64",
        }
    )
    ctx.write_table("bouts", bouts)
    path = ctx.path("bouts_csv")
    with atomic_path(path) as tmp:
        bouts.to_csv(tmp, index=False)
    ctx.record_file(path)


def run(ctx) -> None:
    """Score what the project allows and write ``metrics.parquet`` and ``report.html``."""
    import pandas as pd

    from evaluation.metrics import headline, metrics_frame
    from evaluation.report import ReportData, write_report

    cfg = ctx.config
    notes: list[str] = []
    if any(v.labels is not None for v in ctx.project.videos):
        cls_rows, figures, bouts = _classification(ctx, notes)
    else:
        notes.append("no video has behaviour labels: classification is not run or scored")
        cls_rows, figures, bouts = [], {}, None
    _write_bouts(ctx, bouts)
    reg_rows = _regression(ctx, notes) if cfg.regression else []
    parts = [df for df in (metrics_frame(cls_rows), metrics_frame(reg_rows)) if len(df)]
    metrics = metrics_frame(pd.concat(parts, ignore_index=True) if parts else [])
    ctx.write_table("metrics", metrics)

    history = ctx.read_frame("discover", "history") if cfg.keypoints else None
    data = ReportData(
        title=cfg.title or f"bkind-multi evaluation: {ctx.project.path.name}",
        metrics=metrics,
        stills=_stills(ctx, cfg.stills) if cfg.keypoints else [],
        history=history,
        notes=notes,
        **figures,
    )
    for path in write_report(ctx.path("report"), data, figures_dir=ctx.out_dir / "figures"):
        ctx.record_file(path)
    for note in notes:
        logger.warning("evaluate: %s", note)

    ctx.info.update(
        {
            "MAP_mean": headline(metrics, "MAP_mean"),
            "MAP_std": headline(metrics, "MAP_std"),
            "F1_macro_mean": headline(metrics, "F1_macro_mean"),
            **{
                m: headline(metrics, m)
                for m in metrics["metric"].unique()
                if m.startswith(("pct_mse/", "pixel_error/"))
            },
        }
    )
