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
``report.html`` (self-contained) and ``figures/<name>.png``.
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


@dataclass(frozen=True)
class EvaluateConfig:
    """Settings of the ``evaluate`` stage.

    Attributes
    ----------
    regression
        Run the keypoint regression when the project has ground-truth keypoints.
    stills
        Number of test frames drawn with their discovered keypoints in the report.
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
    title: str | None = None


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
    ),
    run="stages.evaluate:run",
    code=(
        "stages.evaluate",
        "evaluation.metrics",
        "evaluation.regression",
        "evaluation.report",
    ),
    inputs=_inputs,
    needs=_needs,
    description="MAP / F1 of the classifier, keypoint-regression %-MSE, HTML report",
)

AGENT_COLORS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180))


def _classification(ctx, notes: list[str]):
    """Metric rows and figure data of the classifier on the labelled test videos."""
    import numpy as np

    from evaluation.metrics import confusion, labels_to_targets, pr_curve, score_seeds
    from evaluation.report import Ethogram
    from pipeline.config import stage_config
    from stages.classify import RESERVED, read_labels
    from stages.classify import STAGE as CLASSIFY

    multilabel = stage_config(ctx.project, CLASSIFY).multilabel
    behaviours, seeds = None, None
    truth, probs, ethograms = [], {}, []
    for v in ctx.videos:
        if v.split != "test":
            continue
        labels = read_labels(v)
        if labels is None:
            notes.append(f"test video {v.id} has no labels: its predictions are not scored")
            continue
        df = ctx.read_frame("classify", "", v.id)
        beh = [c for c in df.columns if c not in RESERVED]
        s = sorted(int(x) for x in df["seed"].unique())
        if behaviours is None:
            behaviours, seeds = beh, s
        elif beh != behaviours or s != seeds:
            raise BkindError(
                f"{ctx.upstream_path('classify', '', v.id)}: behaviours or seeds differ from "
                "the other videos' (re-run classify)"
            )
        by_seed = {k: g.sort_values("frame") for k, g in df.groupby("seed")}
        frames = by_seed[seeds[0]]["frame"].to_numpy()
        y = labels_to_targets(
            labels, frames, behaviours, multilabel=multilabel, source=str(v.labels)
        )
        truth.append(y)
        for k in seeds:
            if not np.array_equal(by_seed[k]["frame"].to_numpy(), frames):
                raise BkindError(f"classify table of {v.id}: seeds cover different frames")
            probs.setdefault(k, []).append(by_seed[k][behaviours].to_numpy(np.float64))
        pred = by_seed[seeds[0]][behaviours].to_numpy().argmax(axis=1)
        ethograms.append(Ethogram(v.id, frames, y.argmax(axis=1) if multilabel else y, pred))
    if not truth:
        notes.append("no test video has labels: behaviour classification is not scored")
        return [], {}
    y_all = np.concatenate(truth)
    p_all = {k: np.concatenate(p) for k, p in probs.items()}
    rows = score_seeds(y_all, p_all, behaviours, split="test", multilabel=multilabel)
    first = p_all[seeds[0]]
    figures = {
        "behaviours": behaviours,
        "figure_seed": seeds[0],
        "pr_curves": {
            b: c for b in behaviours if (c := pr_curve(y_all, first, behaviours, b)) is not None
        },
        "confusion": confusion(y_all, first, behaviours),
        "ethograms": ethograms,
    }
    logger.info("evaluate: %d labelled test frames, seeds %s", len(y_all), seeds)
    return rows, figures


def _frame_size(v: VideoSpec) -> tuple[int, int]:
    from pipeline.video import probe

    info = probe(v.source, v.fps)
    return info.width, info.height


def _read_gt(v: VideoSpec):
    from pipeline.store import read_table

    df = read_table(v.keypoints_gt).to_pandas()
    if "video_id" in df.columns:
        df = df[df["video_id"].astype(str) == v.id]
    if df.empty:
        raise BkindError(f"{v.keypoints_gt}: no ground-truth keypoints for video {v.id!r}")
    return df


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

    gt_videos = [v for v in ctx.videos if v.keypoints_gt is not None]
    if not any(v.split == "train" for v in gt_videos) or not any(
        v.split == "test" for v in gt_videos
    ):
        notes.append(
            "keypoint regression needs ground-truth keypoints (keypoints_gt) on train and "
            "test videos: skipped"
        )
        return []
    gts = {v.id: _read_gt(v) for v in gt_videos}
    agents = list(range(1, ctx.project.agents + 1))
    tracks = {v.id: ctx.read_frame("segment", "tracks", v.id) for v in gt_videos}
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


def run(ctx) -> None:
    """Score what the project allows and write ``metrics.parquet`` and ``report.html``."""
    import pandas as pd

    from evaluation.metrics import headline, metrics_frame
    from evaluation.report import ReportData, write_report

    cfg = ctx.config
    notes: list[str] = []
    if any(v.labels is not None for v in ctx.project.videos):
        cls_rows, figures = _classification(ctx, notes)
    else:
        notes.append("no video has behaviour labels: classification is not run or scored")
        cls_rows, figures = [], {}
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
