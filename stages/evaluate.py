"""The ``evaluate`` stage: classification metrics, keypoint regression and the HTML report.

A global stage. What it scores depends on what the project provides:

* **behaviour classification** (test videos with ``labels``): per-behaviour AP and F1, MAP and
  macro F1 per seed and their mean +- std over seeds (:mod:`evaluation.metrics`), computed
  over all frames of all labelled test videos together, from the ``predict`` stage's
  probabilities. A behaviour that a test video's labels name but no train video's do has no
  probability column (the classifier never saw it): it is scored with probability 0 and the
  report says so;
* **keypoint regression** (train *and* test videos with ``keypoints_gt``): the bias-free
  linear regression of :mod:`evaluation.regression` from four input sets, each fitted on the
  train videos' frames and scored on the test videos' frames:
  ``keypoints`` (the discovered keypoints of all agents), ``mask_centroid``,
  ``mask_ellipse`` and ``keypoints+centroid``;
* **masks and identities** (test videos with ``masks_gt``, like the keypoints: the test split
  only): the segment stage's masks against the ground-truth masks, per video and ground-truth
  agent: mask IoU, IDF1, ID switches and the share of frames each agent is found
  (:func:`evaluation.identity.mask_metrics`; the metric names are in :func:`_masks`); the
  report shows them with the segment stage's quality warning and contact sheet of every test
  video (also without ``masks_gt``);
* the report also shows stills of the discovered keypoints on test frames and the discovery
  loss curve.

Whatever is missing is skipped and said so in the report (and the log), never scored as 0.

Memory: the keypoint regression, the stills and the mask metrics read their tables a window
of frames at a time (:mod:`evaluation.chunks`, only the columns they use); what stays per
frame is the train frames' regression inputs (the fit needs them all), 2 flags per heatmaps
frame (stills) and 8 G P + G bytes per masked frame (:func:`evaluation.identity.mask_metrics`).

Outputs (``<workdir>/evaluate/``): ``metrics.parquet`` (split, metric, behaviour, seed,
value; see :func:`evaluation.metrics.score_seeds` and
:meth:`evaluation.regression.RegressionResult.as_rows` for the metric names),
``report.html`` (self-contained), ``figures/<name>.png``, and ``bouts.parquet`` /
``bouts.csv`` (video_id, behaviour, start, stop (one past the last frame), mean_probability:
the bouts of every video's post-processed predictions of the first seed, as BORIS and SimBA
users import them; empty without predictions), and ``<video>.ethogram.png`` for every video
without labels: its predicted behaviours over time (first seed, the same decision as the F1
and the bouts), also shown in the report. Bout-level scores (``bout_F1`` per behaviour and
``bout_F1_macro``, with mean and std over seeds; :mod:`evaluation.bouts`) are rows of
``metrics.parquet``.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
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
    # Ground-truth masks are scored on test videos only, so only theirs are read.
    masks_gt = video.masks_gt if video.split == "test" else None
    return [p for p in (video.path, video.labels, video.keypoints_gt, masks_gt) if p is not None]


def _needs(config: EvaluateConfig, project: Project) -> tuple[str, ...]:
    # Without behaviour labels there is nothing to classify; without keypoint scoring
    # (e.g. a run on ground-truth keypoints) discovery is not needed.
    ups = ("segment",)
    if config.keypoints:
        ups += ("heatmaps", "discover")
    if any(v.labels is not None for v in project.videos):
        ups += ("classify", "predict")
    return ups


STAGE = Stage(
    name="evaluate",
    upstream=("segment", "heatmaps", "discover", "classify", "predict"),
    per_video=False,
    config=EvaluateConfig,
    artifacts=(
        Artifact("metrics", METRICS_SCHEMA, per_video=False),
        Artifact("report", None, per_video=False, filename="report.html"),
        Artifact("bouts", BOUTS_SCHEMA, per_video=False),
        Artifact("bouts_csv", None, per_video=False, filename="bouts.csv"),
        Artifact("ethogram", None, filename="{video}.ethogram.png", optional=True),
    ),
    run="stages.evaluate:run",
    code=(
        "stages.evaluate",
        "classifiers.validation",
        "evaluation.bouts",
        "evaluation.chunks",
        "evaluation.identity",
        "evaluation.metrics",
        "evaluation.regression",
        "evaluation.report",
        "evaluation.mask_quality",
        "pipeline.keypoints_gt",
        "pipeline.labels",
    ),
    inputs=_inputs,
    needs=_needs,
    description=(
        "MAP / F1 of the classifier, bouts, ethograms, keypoint-regression %-MSE, "
        "mask IoU / IDF1, HTML report"
    ),
)

AGENT_COLORS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180))


def _thresholds(ctx, trained: list[str], behaviours: list[str]) -> dict[int, object]:
    """seed -> per-behaviour thresholds chosen by classify on its validation share (or {}).

    ``trained`` are the classifier's behaviours, ``behaviours`` the scored ones (the trained
    ones plus any that only test labels name, which keep 0.5: their probability is 0, so they
    are never chosen).
    """
    import numpy as np

    df = ctx.read_frame("classify", "thresholds")
    out = {}
    for seed, g in df.groupby("seed"):
        by_name = dict(zip(g["behaviour"], g["threshold"], strict=True))
        if set(by_name) != set(trained):
            raise BkindError(
                f"{ctx.upstream_path('classify', 'thresholds')}: behaviours differ from the "
                "predict tables' (re-run classify)"
            )
        out[int(seed)] = np.array([by_name.get(b, 0.5) for b in behaviours])
    return out


def _test_labels(ctx) -> dict[str, object]:
    """The labels of every labelled test video (video id -> labels frame)."""
    from pipeline.labels import read_labels

    return {v.id: read_labels(v) for v in ctx.videos if v.split == "test" and v.labels is not None}


def _vocabulary(trained: list[str], labels: dict, notes: list[str]) -> list[str]:
    """The scored behaviours: the classifier's, plus those only the test labels name.

    Such a behaviour never had a train label, so the classifier has no probability for it;
    it is scored with probability 0 (its AP is then its share of the test frames) and the
    report says so, rather than silently dropping its frames.
    """
    from pipeline.labels import behaviour_vocabulary

    names = {str(b) for df in labels.values() for b in df["behavior"]}
    unseen = sorted(names - set(trained))
    for b in unseen:
        notes.append(
            f"behaviour {b!r} has no train label: the classifier cannot predict it (its "
            "probability is 0 in every score)"
        )
    return behaviour_vocabulary([*trained, *unseen]) if unseen else list(trained)


def _write_prediction_ethograms(ctx, ethograms, behaviours) -> dict[str, bytes]:
    """``<video>.ethogram.png`` of each video without labels; video id -> PNG bytes.

    A video that has labels now loses the prediction-only picture of an earlier run (a
    labelled test video's ethogram, against the truth, is in the report).
    """
    from evaluation.report import ethogram_figure
    from pipeline.store import atomic_write_bytes

    for v in ctx.videos:
        if v.labels is not None:
            ctx.path("ethogram", v.id).unlink(missing_ok=True)
    out = {}
    for eth in ethograms:
        out[eth.video_id] = ethogram_figure([eth], behaviours)
        ctx.record_file(atomic_write_bytes(ctx.path("ethogram", eth.video_id), out[eth.video_id]))
    return out


def _classification(ctx, notes: list[str]):
    """Metric rows, figure data and bouts of the classifier's predictions.

    Every video's predictions (the ``predict`` tables) are post-processed (``smooth``; then,
    single-label, the classify stage's validation thresholds and ``min_bout``) and cut into
    bouts; the labelled test videos are scored; every video without labels gets a
    prediction-only ethogram.
    """
    import numpy as np
    import pandas as pd

    from classifiers.validation import decide
    from evaluation.bouts import BOUT_COLUMNS, bout_scores, bouts_frame, drop_short_bouts, smooth
    from evaluation.metrics import confusion, mean_std, metrics_frame, pr_curve, score_seeds
    from evaluation.report import Ethogram
    from pipeline.labels import OTHER, RESERVED, labels_to_targets

    cfg = ctx.config
    multilabel = ctx.upstream_config("classify").multilabel
    test_labels = _test_labels(ctx)
    trained, behaviours, seeds, thresholds, other = None, None, None, {}, None
    truth, probs, decisions, ethograms, bouts = [], {}, {}, [], []
    unlabelled = []
    for v in ctx.videos:
        df = ctx.read_frame("predict", "", v.id)
        beh = [c for c in df.columns if c not in RESERVED]
        s = sorted(int(x) for x in df["seed"].unique())
        if trained is None:
            trained, seeds = beh, s
            behaviours = _vocabulary(trained, test_labels, notes)
            other = behaviours.index(OTHER) if OTHER in behaviours else None
            thresholds = {} if multilabel else _thresholds(ctx, trained, behaviours)
        elif beh != trained or s != seeds:
            raise BkindError(
                f"{ctx.upstream_path('predict', '', v.id)}: behaviours or seeds differ from "
                "the other videos' (re-run predict)"
            )
        by_seed = {k: g.sort_values("frame") for k, g in df.groupby("seed")}
        frames = by_seed[seeds[0]]["frame"].to_numpy()
        post, hard = {}, {}
        for k in seeds:
            if not np.array_equal(by_seed[k]["frame"].to_numpy(), frames):
                raise BkindError(f"predict table of {v.id}: seeds cover different frames")
            p = by_seed[k].reindex(columns=behaviours, fill_value=0.0)
            post[k] = smooth(p.to_numpy(np.float64), cfg.smooth)
            if not multilabel:
                hard[k] = drop_short_bouts(decide(post[k], thresholds.get(k), other), cfg.min_bout)
        if not multilabel:
            bouts.append(bouts_frame(v.id, frames, hard[seeds[0]], post[seeds[0]], behaviours))
        pred = hard[seeds[0]] if not multilabel else post[seeds[0]].argmax(axis=1)
        if v.labels is None:
            unlabelled.append(Ethogram(v.id, frames, None, pred))
        if v.split != "test":
            continue
        labels = test_labels.get(v.id)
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
        ethograms.append(Ethogram(v.id, frames, y.argmax(axis=1) if multilabel else y, pred))
    figures: dict = {}
    drawn = _write_prediction_ethograms(ctx, unlabelled, behaviours)
    if drawn:
        figures.update(
            {
                "prediction_ethograms": drawn,
                "behaviours": behaviours,
                "figure_seed": seeds[0],
                "decision": _decision_text(cfg, bool(thresholds), multilabel),
            }
        )
    bouts_df = (
        pd.concat(bouts, ignore_index=True) if bouts else pd.DataFrame(columns=list(BOUT_COLUMNS))
    )
    if not truth:
        notes.append("no test video has labels: behaviour classification is not scored")
        return [], figures, bouts_df
    y_all = np.concatenate(truth)
    p_all = {k: np.concatenate(p) for k, p in probs.items()}
    d_all = {k: np.concatenate(d) for k, d in decisions.items()} or None
    rows = score_seeds(
        y_all, p_all, behaviours, split="test", multilabel=multilabel, decisions=d_all
    )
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


@dataclass
class _GTVideo:
    """What a first pass over one video's tables found, for the keypoint regression.

    ``n`` is the video's frame count (last tracks frame + 1); the ``*_ordered`` flags say
    whether a table's rows are in frame order (else :class:`evaluation.chunks.FrameStream`
    sorts them); the rest is of the ground-truth rows of frames below ``n``.
    """

    spec: VideoSpec
    n: int = 0
    rows: int = 0
    tracks_ordered: bool = True
    gt_ordered: bool = True
    heat_ordered: bool = True
    beyond: list = field(default_factory=list)
    visible_points: int = 0
    visible_names: set = field(default_factory=set)
    agents: set = field(default_factory=set)
    pairs: dict = field(default_factory=dict)
    heat_pairs: set = field(default_factory=set)


def _gt_file(v: VideoSpec):
    """The keypoints_gt file of ``v`` opened for batches, and the columns to read.

    Raises the errors of :func:`pipeline.keypoints_gt.read_keypoints_gt` (missing or
    unreadable file, missing column).
    """
    import pyarrow.parquet as pq

    from pipeline.keypoints_gt import COLUMNS, KeypointsGTError

    path = v.keypoints_gt
    if not path.is_file():
        raise KeypointsGTError(f"{path}: keypoints_gt file does not exist")
    try:
        # No pre-buffering: it would hold every row group of the file at once.
        file = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
        names = file.schema_arrow.names
    except (pa.ArrowException, OSError) as exc:
        raise KeypointsGTError(f"{path}: not a readable Parquet file ({exc})") from exc
    for c in COLUMNS:
        if c not in names:
            raise KeypointsGTError(
                f"{path}: keypoints_gt has no column {c!r} (needs {', '.join(COLUMNS)})"
            )
    return file, [*COLUMNS, "visible"] if "visible" in names else list(COLUMNS)


def _gt_batches(v: VideoSpec, n: int | None = None) -> Iterator[pa.Table]:
    """The keypoints_gt rows of video ``v`` (of frames below ``n`` if given), batch by batch.

    Without ``video_id`` (the rows are all of ``v``); other columns as in the file.
    """
    import pyarrow.compute as pc

    from pipeline.keypoints_gt import KeypointsGTError

    file, columns = _gt_file(v)
    try:
        for batch in file.iter_batches(batch_size=65_536, columns=columns):
            keep = pc.equal(pc.cast(batch.column("video_id"), pa.string()), v.id)
            if n is not None:
                keep = pc.and_(keep, pc.less(batch.column("frame"), n))
            yield pa.Table.from_batches([batch]).filter(keep).drop_columns(["video_id"])
    except (pa.ArrowException, OSError) as exc:
        raise KeypointsGTError(f"{v.keypoints_gt}: not a readable Parquet file ({exc})") from exc


def _gt_stream(s: _GTVideo):
    from evaluation.chunks import FrameStream

    file, columns = _gt_file(s.spec)
    schema = pa.schema([file.schema_arrow.field(c) for c in columns if c != "video_id"])
    return FrameStream(
        lambda: _gt_batches(s.spec, s.n), schema, s.gt_ordered, str(s.spec.keypoints_gt)
    )


def _artifact_stream(ctx, stage: str, artifact: str, v: VideoSpec, columns, ordered: bool):
    """An upstream table of ``v`` (only ``columns``) as a :class:`evaluation.chunks.FrameStream`."""
    import pyarrow.parquet as pq

    from evaluation.chunks import FrameStream

    path = ctx.upstream_path(stage, artifact, v.id)
    batches = ctx.iter_table(stage, artifact, v.id, columns=list(columns))
    schema = pq.read_schema(path)
    return FrameStream(
        lambda: batches, pa.schema([schema.field(c) for c in columns]), ordered, str(path)
    )


def _first_pass(ctx, v: VideoSpec, use_kp: bool) -> _GTVideo:
    """One pass over the video's tracks, ground truth and heatmaps (see :class:`_GTVideo`)."""
    import numpy as np

    from evaluation.chunks import FrameOrder
    from pipeline.keypoints_gt import KeypointsGTError

    s = _GTVideo(v)
    order = FrameOrder()
    for t in ctx.iter_table("segment", "tracks", v.id, columns=["frame"]):
        frames = t.column("frame").to_numpy()
        order.add(frames)
        if len(frames):
            s.n = max(s.n, int(frames.max()) + 1)
    s.tracks_ordered = order.ordered
    order = FrameOrder()
    for t in _gt_batches(v):
        s.rows += t.num_rows
        frames = t.column("frame").to_numpy()
        order.add(frames)
        within = frames < s.n
        if not within.all():
            s.beyond.append(np.unique(frames[~within]))
        gt = t.filter(within).to_pandas()
        visible = _visible(gt)
        s.visible_points += len(visible)
        s.visible_names.update(str(k) for k in visible["keypoint"].unique())
        s.agents.update(str(a) for a in gt["agent"].unique())
        for pair in gt[["agent", "keypoint"]].drop_duplicates().itertuples(index=False):
            s.pairs.setdefault(tuple(pair))
    if not s.rows:
        raise KeypointsGTError(f"{v.keypoints_gt}: keypoints_gt has no rows with video_id {v.id!r}")
    s.gt_ordered = order.ordered
    if use_kp:
        order = FrameOrder()
        for t in ctx.iter_table("heatmaps", "", v.id, columns=["frame", "agent", "keypoint"]):
            order.add(t.column("frame").to_numpy())
            pairs = t.select(["agent", "keypoint"]).group_by(["agent", "keypoint"]).aggregate([])
            agent, keypoint = (pairs.column(c).to_pylist() for c in ("agent", "keypoint"))
            s.heat_pairs.update(zip(agent, keypoint, strict=True))
        s.heat_ordered = order.ordered
    return s


def _beyond_note(s: _GTVideo, notes: list[str]) -> None:
    """Ground-truth rows past the video's last frame have nothing to compare with: say so.

    They are left out (:func:`_gt_batches` with ``n``), not counted as frames where an agent
    was not found.
    """
    import numpy as np

    if not s.beyond:
        return
    frames = np.unique(np.concatenate(s.beyond))
    notes.append(
        f"{s.spec.keypoints_gt}: {len(frames)} ground-truth frame(s) of video {s.spec.id!r} "
        f"({int(frames.min())}..{int(frames.max())}) lie beyond its last frame {s.n - 1}: "
        "not scored"
    )


def _visible(gt):
    ok = gt["x"].notna() & gt["y"].notna()
    if "visible" in gt.columns:
        ok &= gt["visible"].fillna(False).astype(bool)
    return gt[ok]


def _gt_problem(gt_videos: list[_GTVideo], notes: list[str]) -> str | None:
    """Why the ground truth cannot score a regression (None if it can); notes a mismatch.

    Without a visible point on one side, or with no keypoint name that train and test share,
    every score would be NaN "over 0 points".
    """
    names: dict[str, set[str]] = {}
    for split in ("train", "test"):
        vids = [s for s in gt_videos if s.spec.split == split]
        if not any(s.visible_points for s in vids):
            files = ", ".join(sorted({str(s.spec.keypoints_gt) for s in vids}))
            return f"the {split} ground truth ({files}) has no visible point (all NaN or hidden)"
        names[split] = {k for s in vids for k in s.visible_names}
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


def _match_agents(ctx, s: _GTVideo, agents: list[int]):
    """:func:`evaluation.regression.match_gt_agents` of one video, a window of frames at a time."""
    import numpy as np

    from evaluation.chunks import windows
    from evaluation.regression import agent_votes, assign_agents

    names = sorted(s.agents)
    streams = [
        _gt_stream(s),
        _artifact_stream(
            ctx, "segment", "tracks", s.spec, ("frame", "agent", "cx", "cy"), s.tracks_ordered
        ),
    ]
    votes, frames = np.zeros((len(names), len(agents))), 0
    for gt, tracks in windows(streams):
        v, f = agent_votes(gt, tracks, names, agents)
        votes += v
        frames += f
    return assign_agents(votes, names, agents, frames)


class _TestFrames:
    """Test frames for the input sets' regressions, scored every ``chunk`` frames or more.

    Frames of consecutive windows (and videos) are pooled first, so a test split of up to
    ``chunk`` frames is scored in one piece, exactly as before streaming.
    """

    def __init__(self, regressions: dict, chunk: int):
        self.regressions = regressions
        self.chunk = chunk
        self.frames = 0
        self._pending: list[tuple] = []
        self._rows = 0

    def add(self, y, inputs: dict, size: tuple[int, int]) -> None:
        import numpy as np

        self._pending.append((y, inputs, np.tile(size, (len(y), 1))))
        self._rows += len(y)
        self.frames += len(y)
        if self._rows >= self.chunk:
            self.flush()

    def flush(self) -> None:
        import numpy as np

        if not self._pending:
            return
        y = np.concatenate([p[0] for p in self._pending])
        size = np.concatenate([p[2] for p in self._pending])
        for name, reg in self.regressions.items():
            reg.score(np.concatenate([p[1][name] for p in self._pending]), y, size)
        self._pending, self._rows = [], 0


def _regression(ctx, notes: list[str], chunk: int | None = None) -> list[tuple]:
    """Metric rows of the keypoint regression from each input set.

    Every table is read a window of ``chunk`` frames at a time (default
    :data:`evaluation.chunks.FRAME_CHUNK`): a first pass over each video collects what the
    checks, the agent matching and the column order need, then the train frames' inputs and
    targets are built window by window and kept (the fit needs them all), and the test
    frames are scored window by window (:class:`evaluation.regression.KeypointRegression`),
    so memory does not grow with the test videos.
    """
    import numpy as np

    from evaluation.chunks import FRAME_CHUNK, windows
    from evaluation.regression import (
        KeypointRegression,
        keypoint_matrix,
        mask_centroid_inputs,
        mask_ellipse_inputs,
    )

    chunk = chunk or FRAME_CHUNK
    gt_videos = [v for v in ctx.videos if v.keypoints_gt is not None]
    if not any(v.split == "train" for v in gt_videos) or not any(
        v.split == "test" for v in gt_videos
    ):
        notes.append(
            "keypoint regression needs ground-truth keypoints (keypoints_gt) on train and "
            "test videos: skipped"
        )
        return []
    for v in gt_videos:
        _gt_file(v)
    use_kp = ctx.config.keypoints
    info = {v.id: _first_pass(ctx, v, use_kp) for v in gt_videos}
    for s in info.values():
        _beyond_note(s, notes)
    problem = _gt_problem(list(info.values()), notes)
    if problem:
        notes.append(f"keypoint regression skipped: {problem}")
        return []
    agents = list(range(1, ctx.project.agents + 1))
    names = sorted({a for s in info.values() for a in s.agents})
    renumber: dict[str, dict[int, int]] = {}
    if ctx.config.match_agents and len(names) <= len(agents):
        # Renumber each video's slots in its GT agents' order: input slot k then follows the
        # same animal (GT agent) in every video, and the targets keep their own order.
        for v in gt_videos:
            m = _match_agents(ctx, info[v.id], agents)
            owned = [m.slot_of[g] for g in names if g in m.slot_of]
            order_slots = owned + [a for a in agents if a not in owned]
            renumber[v.id] = {old: new for new, old in enumerate(order_slots, start=1)}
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

    def key(c):
        return (str(c[0]), str(c[1]))

    # Distinct (agent, keypoint) pairs, each one input column, in first-seen order before
    # the (stable) sort. Only mask slots are renumbered: agent 0 (the whole frame,
    # ``masking: none``) is no slot and stays agent 0.
    gt_cols = sorted(dict.fromkeys(p for s in info.values() for p in s.pairs), key=key)
    kp_cols = sorted(
        {(renumber.get(vid, {}).get(a, a), k) for vid, s in info.items() for a, k in s.heat_pairs},
        key=key,
    )
    parts = [str(k) for _, k in gt_cols]
    ellipse = ("frame", "agent", "cx", "cy", "angle", "major", "minor")

    def frames_of(v: VideoSpec) -> Iterator[tuple]:
        """(targets, [(input set, inputs)]) of the video's GT frames, window by window."""
        s, size = info[v.id], _frame_size(v)
        streams = [
            _gt_stream(s),
            _artifact_stream(ctx, "segment", "tracks", v, ellipse, s.tracks_ordered),
        ]
        if use_kp:
            kp = ("frame", "agent", "keypoint", "x", "y")
            streams.append(_artifact_stream(ctx, "heatmaps", "", v, kp, s.heat_ordered))
        src = str(v.keypoints_gt)
        tsrc = str(ctx.upstream_path("segment", "tracks", v.id))
        for gt, tracks, *heat in windows(streams, chunk):
            if v.id in renumber:
                tracks = tracks.assign(agent=tracks["agent"].map(renumber[v.id]))
                for i, table in enumerate(heat):
                    slots = table["agent"].map(renumber[v.id])
                    heat[i] = table.assign(
                        agent=slots.fillna(table["agent"]).astype(table["agent"].dtype)
                    )
            frames = np.sort(gt["frame"].unique())
            y, _ = keypoint_matrix(gt, frames, size, columns=gt_cols, source=src)
            cen, _ = mask_centroid_inputs(tracks, frames, size, agents, source=tsrc)
            ell, _ = mask_ellipse_inputs(tracks, frames, size, agents, source=tsrc)
            inputs = [("mask_centroid", cen), ("mask_ellipse", ell)]
            if use_kp:
                kp, _ = keypoint_matrix(
                    heat[0],
                    frames,
                    size,
                    columns=kp_cols,
                    source=str(ctx.upstream_path("heatmaps", "", v.id)),
                )
                inputs = [("keypoints", kp), *inputs, ("keypoints+centroid", np.hstack([kp, cen]))]
            yield y, inputs, size

    # The fit needs every train frame; the test frames are only scored, a chunk at a time.
    ys, xs = [], {}
    for v in gt_videos:
        if v.split == "train":
            for y, inputs, _ in frames_of(v):
                ys.append(y)
                for name, x in inputs:
                    xs.setdefault(name, []).append(x)
    y_train = np.concatenate(ys)
    regs = {
        name: KeypointRegression(np.concatenate(x), y_train, parts, name=name)
        for name, x in xs.items()
    }
    del ys, xs, y_train
    test = _TestFrames(regs, chunk)
    for v in gt_videos:
        if v.split == "test":
            for y, inputs, size in frames_of(v):
                test.add(y, dict(inputs), size)
    test.flush()
    rows: list[tuple] = []
    dropped: dict[int, list[str]] = {}
    for name, reg in regs.items():
        result = reg.result()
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
            f"keypoint regression from {', '.join(names)}: {count} of {test.frames} test "
            "frames have missing inputs (an agent not found) and are not scored"
        )
    return rows


def _report_videos(videos: list[VideoSpec]) -> list[VideoSpec]:
    """The videos the report shows frames of: the test videos (all videos when none is)."""
    return [v for v in videos if v.split == "test"] or list(videos)


def _mask_pngs(path: Path, video_id: str | None = None) -> Iterator[tuple[int, bytes]]:
    """``(frame, PNG bytes)`` of a masks file in frame order, a batch of rows at a time.

    With ``video_id``, only that video's rows are kept when the file has a ``video_id``
    column (a ``masks_gt`` file may hold several videos). Rows out of frame order are sorted
    first, which holds their compressed PNGs (not decoded label maps) in memory; the segment
    stage and ``bkind synth`` write them in order.
    """
    import numpy as np
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    # No pre-buffering: it would read every row group's PNGs before the first batch.
    file = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
    keys = ["frame"]
    if video_id is not None and "video_id" in file.schema_arrow.names:
        keys = ["video_id", "frame"]

    def batches(columns):
        for batch in file.iter_batches(columns=columns, batch_size=64):
            if "video_id" in keys:
                ids = pc.cast(batch.column("video_id"), pa.string())
                batch = batch.filter(pc.equal(ids, video_id))
            yield batch

    def rows():
        for batch in batches([*keys, "labels_png"]):
            yield from zip(
                batch.column("frame").to_pylist(),
                batch.column("labels_png").to_pylist(),
                strict=True,
            )

    # A first pass over the frame numbers only: are they strictly increasing?
    ordered, last = True, None
    for batch in batches(keys):
        frames = batch.column("frame").to_numpy()
        if len(frames) == 0:
            continue
        if (last is not None and frames[0] <= last) or np.any(np.diff(frames) <= 0):
            ordered = False
            break
        last = frames[-1]
    if not ordered:
        logger.info("%s: mask rows of %s are not in frame order: sorting", path, video_id)
        yield from sorted(rows(), key=lambda r: r[0])
    else:
        yield from rows()


def _paired_masks(gt, pred, seen: dict) -> Iterator[tuple[int, object, object]]:
    """``(frame, gt_map, pred_map)`` for the frames both PNG streams have, in frame order.

    Only those frames are decoded. ``seen`` counts the pairs (``paired``) and collects the
    ground-truth frames without a predicted frame (``unmatched``), the last predicted frame
    read (``last``) and the largest ground-truth label (``max_label``).
    """
    from pipeline.masks import decode_label_map

    cur = next(pred, None)
    for f, g in gt:
        while cur is not None and cur[0] < f:
            seen["last"] = cur[0]
            cur = next(pred, None)
        if cur is None or cur[0] != f:
            seen["unmatched"].append(int(f))
            continue
        seen["last"] = cur[0]
        g = decode_label_map(g)
        seen["max_label"] = max(seen["max_label"], int(g.max(initial=0)))
        seen["paired"] += 1
        yield int(f), g, decode_label_map(cur[1])
    for f, _ in itertools.chain([cur] if cur is not None else [], pred):
        seen["last"] = f


def _masks(ctx, notes: list[str]) -> list[tuple]:
    """Metric rows of the segment masks against the test videos' ground-truth masks.

    Each test video with ``masks_gt`` is scored on the frames its ground truth has
    (:func:`evaluation.identity.mask_metrics`, IoU threshold 0.5): per video ``mask_IoU/<video>``,
    ``IDF1/<video>``, ``ID_switches/<video>``, ``mask_frames/<video>``, and per ground-truth
    agent (in the ``behaviour`` column) ``mask_IoU_agent/<video>``, ``mask_found/<video>``
    (share of its frames its slot overlaps it with IoU >= 0.5) and ``mask_slot/<video>`` (the
    slot matched to it); over all of them ``mask_IoU``, ``IDF1``, ``ID_switches``,
    ``mask_found`` and ``mask_frames`` (:func:`evaluation.identity.pooled_mask_metrics`).
    Both sides are streamed, one frame at a time.
    """
    from evaluation.identity import mask_metrics, pooled_mask_metrics

    test = [v for v in ctx.videos if v.split == "test"]
    gt_videos = [v for v in test if v.masks_gt is not None]
    if not gt_videos:
        if any(v.masks_gt is not None for v in ctx.videos):
            notes.append("only train videos have ground-truth masks (masks_gt): masks not scored")
        return []
    n = ctx.project.agents
    rows: list[tuple] = []
    results = []
    for v in gt_videos:
        pred_path = ctx.upstream_path("segment", "masks", v.id)
        seen: dict = {"paired": 0, "unmatched": [], "last": -1, "max_label": 0}
        pairs_gt, pairs_pred = itertools.tee(
            _paired_masks(_mask_pngs(v.masks_gt, v.id), _mask_pngs(pred_path), seen)
        )
        try:
            m = mask_metrics(
                ((f, p) for f, _, p in pairs_pred), ((f, g) for f, g, _ in pairs_gt), n, n
            )
        except ValueError as err:
            if seen["paired"]:
                raise BkindError(f"{v.masks_gt} against {pred_path}: {err}") from None
            m = None
        lost = seen["unmatched"]
        if lost:
            where = (
                f"lie beyond its last frame {seen['last']}"
                if min(lost) > seen["last"]
                else f"have no frame in {pred_path}"
            )
            notes.append(
                f"{v.masks_gt}: {len(lost)} ground-truth frame(s) of video {v.id!r} "
                f"({min(lost)}..{max(lost)}) {where}: not scored"
            )
        if m is None:
            notes.append(f"{v.masks_gt}: no frame of video {v.id!r} to score its masks on")
            continue
        if seen["max_label"] > n:
            notes.append(
                f"{v.masks_gt}: video {v.id!r} has ground-truth ids up to {seen['max_label']}, "
                f"more than the project's {n} agents: ids above {n} are not scored"
            )
        results.append(m)
        rows += [
            ("test", f"mask_IoU/{v.id}", None, None, m.mean_iou),
            ("test", f"IDF1/{v.id}", None, None, m.idf1),
            ("test", f"ID_switches/{v.id}", None, None, float(m.id_switches)),
            ("test", f"mask_frames/{v.id}", None, None, float(m.frames)),
        ]
        for g in sorted(m.iou):
            slot = float(m.mapping.get(g, float("nan")))
            rows += [
                ("test", f"mask_IoU_agent/{v.id}", str(g), None, m.iou[g]),
                ("test", f"mask_found/{v.id}", str(g), None, m.found[g]),
                ("test", f"mask_slot/{v.id}", str(g), None, slot),
            ]
        logger.info(
            "evaluate: masks of %s: IoU %.3f, IDF1 %.3f, %d ID switches over %d frames",
            v.id,
            m.mean_iou,
            m.idf1,
            m.id_switches,
            m.frames,
        )
    if results:
        pooled = pooled_mask_metrics(results)
        rows += [
            ("test", name, None, None, pooled[key])
            for name, key in (
                ("mask_IoU", "mask_IoU"),
                ("IDF1", "IDF1"),
                ("ID_switches", "ID_switches"),
                ("mask_found", "found"),
                ("mask_frames", "frames"),
            )
        ]
    return rows


def mask_quality(workdir: Path, videos: list[VideoSpec]) -> list:
    """The segment stage's quality warning and contact sheet of each video the report shows.

    Parameters
    ----------
    workdir
        The project's work directory (the segment stage's outputs are in ``segment/``).
    videos
        The project's videos; the test videos are shown (all of them when none is a test
        video).

    Returns
    -------
    list of evaluation.report.MaskQuality
        One per shown video; a missing quality table or contact sheet (imported masks draw
        none) is ``None`` there.
    """
    from evaluation.mask_quality import QUALITY_SCHEMA, quality_warning
    from evaluation.report import MaskQuality
    from pipeline.store import TableSpec, read_table

    out = []
    folder = Path(workdir) / "segment"
    for v in _report_videos(videos):
        table = folder / f"{v.id}.quality.parquet"
        sheet = folder / f"{v.id}.sheet.png"
        quality = read_table(table, TableSpec(QUALITY_SCHEMA)) if table.is_file() else None
        out.append(
            MaskQuality(
                video_id=v.id,
                checked=quality is not None,
                warning=None if quality is None else quality_warning(v.id, quality),
                sheet=sheet.read_bytes() if sheet.is_file() else None,
            )
        )
    return out


def _complete_frames(ctx, v: VideoSpec):
    """Frames of ``v``'s heatmaps where every point is finite (all its frames when none is).

    Read in batches; per frame of the video it keeps two flags (2 bytes a frame).
    """
    import numpy as np

    seen = np.zeros(0, bool)
    broken = np.zeros(0, bool)
    for t in ctx.iter_table("heatmaps", "", v.id, columns=["frame", "x", "y"]):
        frames = t.column("frame").to_numpy()
        if not len(frames):
            continue
        if frames.max() >= len(seen):
            grow = max(int(frames.max()) + 1, 2 * len(seen)) - len(seen)
            seen = np.concatenate([seen, np.zeros(grow, bool)])
            broken = np.concatenate([broken, np.zeros(grow, bool)])
        x, y = t.column("x").to_numpy(), t.column("y").to_numpy()
        seen[frames] = True
        broken[frames[~(np.isfinite(x) & np.isfinite(y))]] = True
    complete = np.flatnonzero(seen & ~broken)
    return (complete if len(complete) else np.flatnonzero(seen)).astype(np.int32)


def _heat_rows(ctx, v: VideoSpec, frames):
    """The heatmaps rows of ``frames`` (file order), as a DataFrame."""
    import numpy as np
    import pyarrow.compute as pc

    wanted = pa.array(np.unique(frames), pa.int32())
    parts = [
        t.filter(pc.is_in(t.column("frame"), value_set=wanted))
        for t in ctx.iter_table("heatmaps", "", v.id)
    ]
    return pa.concat_tables(parts).to_pandas()


def _stills(ctx, n: int) -> list[tuple[str, object]]:
    """Up to ``n`` test frames (spread over the test videos) with the keypoints drawn."""
    import cv2
    import numpy as np

    from pipeline.video import read_frames

    test = [v for v in ctx.videos if v.split == "test"] or list(ctx.videos)
    if n <= 0 or not test:
        return []
    out = []
    per_video = [n // len(test) + (i < n % len(test)) for i in range(len(test))]
    for v, k in zip(test, per_video, strict=True):
        if k == 0:
            continue
        frames = _complete_frames(ctx, v)
        chosen = frames[np.linspace(0, len(frames) - 1, k).round().astype(int)]
        heat = _heat_rows(ctx, v, chosen)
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
    mask_rows = _masks(ctx, notes)
    parts = [df for df in (metrics_frame(r) for r in (cls_rows, reg_rows, mask_rows)) if len(df)]
    metrics = metrics_frame(pd.concat(parts, ignore_index=True) if parts else [])
    ctx.write_table("metrics", metrics)

    history = ctx.read_frame("discover", "history") if cfg.keypoints else None
    data = ReportData(
        title=cfg.title or f"bkind-multi evaluation: {ctx.project.path.name}",
        metrics=metrics,
        stills=_stills(ctx, cfg.stills) if cfg.keypoints else [],
        history=history,
        notes=notes,
        masks=mask_quality(ctx.project.workdir, ctx.videos),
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
            **{m: headline(metrics, m) for m in ("mask_IoU", "IDF1", "ID_switches")},
        }
    )
