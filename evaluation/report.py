"""The evaluation report: one self-contained HTML file (figures embedded as PNG data URIs).

The report is built from a :class:`ReportData`: the rows of ``metrics.parquet`` (the single
source of every number shown) plus the arrays the figures need. Every string that comes from
user data (video ids, behaviour and body-part names, captions, comparison labels) is
HTML-escaped; the page loads nothing from the network, so it opens offline.

Figures are drawn with matplotlib's Agg canvas (no display, no global pyplot state) and are
also returned as PNG bytes so a caller can write them beside the report.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.labels import OTHER


@dataclass
class Ethogram:
    """Ground truth and prediction of one video over time (class indices per frame).

    ``truth`` is ``None`` for a video without labels: its ethogram shows the prediction only.
    """

    video_id: str
    frames: np.ndarray
    truth: np.ndarray | None
    prediction: np.ndarray


@dataclass
class MaskQuality:
    """What the segment stage says about one video's masks, for the report.

    Attributes
    ----------
    video_id
        The video.
    checked
        Whether the segment stage wrote a quality table for it.
    warning
        Its one-line quality warning (:func:`evaluation.mask_quality.quality_warning`);
        ``None`` when nothing looked wrong (or nothing was checked).
    sheet
        The contact sheet (``segment/<video>.sheet.png``) as PNG bytes; ``None`` when the
        segment method draws none (imported masks).
    """

    video_id: str
    checked: bool = False
    warning: str | None = None
    sheet: bytes | None = None


@dataclass
class ReportData:
    """Everything the report shows.

    Attributes
    ----------
    title
        Page title.
    metrics
        Rows of the ``metrics.parquet`` contract (split, metric, behaviour, seed, value), as
        written by :func:`evaluation.metrics.score_seeds` and
        :meth:`evaluation.regression.RegressionResult.as_rows`.
    behaviours
        Behaviour names in class-index order (for the figures).
    figure_seed
        The seed whose predictions the PR curves, confusion matrix and ethograms show.
    pr_curves
        behaviour -> (precision, recall) arrays.
    confusion
        ``(C, C)`` counts, rows ground truth, columns prediction.
    ethograms
        Labelled test videos over time.
    prediction_ethograms
        Video id -> PNG (:func:`ethogram_figure` of a prediction-only :class:`Ethogram`) of
        each video without labels, already written beside the report by the caller.
    stills
        ``(caption, RGB uint8 image)`` pairs, already drawn by the caller.
    history
        Discovery training history (columns ``epoch`` or ``step`` and one or more ``*loss*``
        columns).
    comparison
        Result-set label -> metrics rows of that run (e.g. ground-truth keypoints, B-KinD,
        B-KinD-multi), shown side by side.
    notes
        Free-text lines shown at the top (e.g. what was missing and therefore skipped).
    bout_scores
        Bout-level scores of ``figure_seed`` (:func:`evaluation.bouts.bout_scores`).
    decision
        How the hard predictions behind F1, bouts and ethograms were made, in words.
    masks
        The segment stage's quality warning and contact sheet of each test video, shown in
        the "Masks and identities" section with the mask metric rows of ``metrics``.
    """

    title: str = "bkind-multi evaluation"
    metrics: pd.DataFrame | None = None
    behaviours: Sequence[str] = ()
    figure_seed: int | None = None
    pr_curves: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    confusion: np.ndarray | None = None
    ethograms: Sequence[Ethogram] = ()
    prediction_ethograms: Mapping[str, bytes] = field(default_factory=dict)
    stills: Sequence[tuple[str, np.ndarray]] = ()
    history: pd.DataFrame | None = None
    comparison: Mapping[str, pd.DataFrame] = field(default_factory=dict)
    notes: Sequence[str] = ()
    bout_scores: pd.DataFrame | None = None
    decision: str = "the most probable behaviour (argmax)"
    masks: Sequence[MaskQuality] = ()


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _fmt(value: float, digits: int = 3) -> str:
    return (
        "n/a"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else f"{value:.{digits}f}"
    )


def _pm(mean: float, std: float, digits: int = 3) -> str:
    if mean is None or math.isnan(mean):
        return "n/a"
    if std is None or math.isnan(std):
        return _fmt(mean, digits)
    return f"{mean:.{digits}f} &plusmn; {std:.{digits}f}"


def _value(m: pd.DataFrame, metric: str, behaviour: str | None = None) -> float:
    sel = m[m["metric"] == metric]
    sel = sel[sel["behaviour"].isna()] if behaviour is None else sel[sel["behaviour"] == behaviour]
    sel = sel[sel["seed"].isna()]
    return float(sel["value"].iloc[0]) if len(sel) else math.nan


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def _image_png(image: np.ndarray) -> bytes:
    from matplotlib.image import imsave

    buf = io.BytesIO()
    imsave(buf, np.ascontiguousarray(image), format="png")
    return buf.getvalue()


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], escape_cells: bool = False) -> str:
    """An HTML table; ``header`` is escaped, cells are escaped when ``escape_cells``."""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{_e(c) if escape_cells else c}</td>" for c in row) + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def pr_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> bytes:
    """Precision-recall curves, one line per behaviour."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 4))
    ax = fig.add_subplot()
    for color, (name, (precision, recall)) in zip(
        _colors(len(curves)), curves.items(), strict=True
    ):
        ax.step(recall, precision, where="post", color=color, label=str(name))
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02))
    ax.legend(fontsize=8, loc="lower left")
    return _png(fig)


def confusion_figure(matrix: np.ndarray, behaviours: Sequence[str]) -> bytes:
    """Row-normalised confusion matrix with the counts written in the cells."""
    from matplotlib.figure import Figure

    matrix = np.asarray(matrix)
    rows = matrix.sum(axis=1, keepdims=True)
    share = np.divide(matrix, rows, out=np.zeros(matrix.shape, float), where=rows > 0)
    n = len(behaviours)
    fig = Figure(figsize=(1.2 + 0.7 * n, 1.0 + 0.6 * n))
    ax = fig.add_subplot()
    im = ax.imshow(share, vmin=0, vmax=1, cmap="Blues")
    for i in range(n):
        for j in range(n):
            ax.text(
                j,
                i,
                str(int(matrix[i, j])),
                ha="center",
                va="center",
                fontsize=8,
                color="white" if share[i, j] > 0.5 else "black",
            )
    ax.set_xticks(range(n), [str(b) for b in behaviours], rotation=45, ha="right")
    ax.set_yticks(range(n), [str(b) for b in behaviours])
    ax.set(xlabel="predicted", ylabel="ground truth")
    fig.colorbar(im, ax=ax, fraction=0.046, label="share of the row")
    return _png(fig)


def ethogram_figure(ethograms: Sequence[Ethogram], behaviours: Sequence[str]) -> bytes:
    """Per video two bars over time, ground truth and prediction, coloured by behaviour.

    A video without ground truth (``truth`` None) has the prediction bar only.
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    colors = _colors(len(behaviours))
    if OTHER in behaviours:
        colors[list(behaviours).index(OTHER)] = (0.93, 0.93, 0.93, 1.0)
    cmap = ListedColormap(colors)
    fig = Figure(figsize=(9, 0.9 + 0.8 * len(ethograms)))
    axes = fig.subplots(len(ethograms), 1, squeeze=False)[:, 0]
    for ax, eth in zip(axes, ethograms, strict=True):
        rows = [eth.prediction] if eth.truth is None else [eth.truth, eth.prediction]
        img = np.stack(rows).astype(float)
        extent = (float(eth.frames[0]), float(eth.frames[-1]) + 1, len(rows) - 0.5, -0.5)
        ax.imshow(
            img,
            aspect="auto",
            interpolation="nearest",
            cmap=cmap,
            vmin=-0.5,
            vmax=len(behaviours) - 0.5,
            extent=extent,
        )
        names = ["predicted"] if eth.truth is None else ["truth", "predicted"]
        ax.set_yticks(range(len(rows)), names, fontsize=8)
        ax.set_title(str(eth.video_id), fontsize=9, loc="left")
    axes[-1].set_xlabel("frame")
    fig.legend(
        handles=[Patch(color=c, label=str(b)) for b, c in zip(behaviours, colors, strict=True)],
        loc="upper center",
        ncol=min(len(behaviours), 6),
        fontsize=8,
        bbox_to_anchor=(0.5, 1.0 + 0.12 / max(len(ethograms), 1)),
    )
    return _png(fig)


def loss_figure(history: pd.DataFrame) -> bytes:
    """Every ``*loss*`` column of a training history against ``step`` (or ``epoch``)."""
    from matplotlib.figure import Figure

    x_col = next((c for c in ("step", "epoch") if c in history.columns), None)
    losses = [
        c for c in history.columns if "loss" in str(c) and pd.api.types.is_numeric_dtype(history[c])
    ]
    if not losses:
        raise ValueError(f"training history has no loss column (columns: {list(history.columns)})")
    x = history[x_col].to_numpy() if x_col else np.arange(len(history))
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    for c in losses:
        ax.plot(x, history[c].to_numpy(), label=str(c))
    ax.set(xlabel=x_col or "row", ylabel="loss")
    if len(losses) > 1:
        ax.legend(fontsize=8)
    return _png(fig)


def _bouts_section(scores: pd.DataFrame, seed_note: str) -> str:
    rows = [
        [
            _e(r.behaviour),
            str(int(r.true_bouts)),
            str(int(r.found)),
            str(int(r.missed)),
            str(int(r.predicted_bouts)),
            str(int(r["false"])),
            _fmt(r.F1),
        ]
        for _, r in scores.iterrows()
    ]
    return (
        f"<h3>Bouts{seed_note}</h3><p>A true bout is found when at least half of its frames are "
        "predicted as its behaviour; a predicted bout is false when less than half of it is. "
        "All bouts of every video are in <code>bouts.csv</code>.</p>"
        + _table(["behaviour", "true", "found", "missed", "predicted", "false", "bout F1"], rows)
    )


def _classification_section(m: pd.DataFrame, behaviours: Sequence[str]) -> str:
    names = list(behaviours) or list(
        dict.fromkeys(m.loc[m["metric"] == "AP", "behaviour"].dropna())
    )
    n_seeds = m.loc[m["metric"] == "MAP", "seed"].nunique()
    rows = []
    for b in names:
        rows.append(
            [
                _e(b),
                _pm(_value(m, "AP_mean", b), _value(m, "AP_std", b)),
                _pm(_value(m, "F1_mean", b), _value(m, "F1_std", b)),
                _pm(_value(m, "bout_F1_mean", b), _value(m, "bout_F1_std", b))
                if b != OTHER
                else "",
                "(not in MAP)" if b == OTHER else "",
            ]
        )
    summary = (
        f"<p class='headline'>MAP (behaviours other than '{OTHER}'): "
        f"<b>{_pm(_value(m, 'MAP_mean'), _value(m, 'MAP_std'))}</b>; macro F1: "
        f"<b>{_pm(_value(m, 'F1_macro_mean'), _value(m, 'F1_macro_std'))}</b> "
        f"(mean &plusmn; std over {n_seeds} seed{'s' if n_seeds != 1 else ''}, test split)</p>"
    )
    return summary + _table(["behaviour", "AP", "F1 (frames)", "bout F1", ""], rows)


def _regression_names(m: pd.DataFrame) -> list[str]:
    return [s.split("/", 1)[1] for s in dict.fromkeys(m["metric"]) if s.startswith("pct_mse/")]


def _regression_section(m: pd.DataFrame) -> str:
    names = _regression_names(m)
    rows = [
        [
            _e(n),
            _fmt(_value(m, f"pct_mse/{n}"), 4),
            _fmt(_value(m, f"pixel_error/{n}"), 2),
            _fmt(_value(m, f"regression_points/{n}"), 0),
            _fmt(_value(m, f"regression_dropped_frames/{n}"), 0),
        ]
        for n in names
    ]
    out = _table(
        ["inputs", "%-MSE", "mean error (px)", "scored points", "test frames dropped"], rows
    )
    parts = list(
        dict.fromkeys(m.loc[m["metric"].str.startswith("pct_mse_part/"), "behaviour"].dropna())
    )
    if parts:
        part_rows = [
            [_e(p), *[_fmt(_value(m, f"pct_mse_part/{n}", p), 4) for n in names]] for p in parts
        ]
        out += "<h3>%-MSE per body part</h3>" + _table(["body part", *names], part_rows)
    return out


def _mask_videos(m: pd.DataFrame) -> list[str]:
    return [s.split("/", 1)[1] for s in dict.fromkeys(m["metric"]) if s.startswith("mask_IoU/")]


def _masks_section(m: pd.DataFrame | None, quality: Sequence[MaskQuality]) -> tuple[str, dict]:
    """The "Masks and identities" section and its figures (the contact sheets)."""
    figures: dict[str, bytes] = {}
    videos = [] if m is None else _mask_videos(m)
    out = ["<h2>Masks and identities</h2>"]
    if videos:
        out.append(
            "<p>The segment stage's masks against the ground-truth masks (masks_gt) of the "
            "test videos. Each ground-truth animal is matched to one mask slot for the whole "
            "video (the slot with the highest summed IoU); IoU is its mean over the frames "
            "where the animal is present; <i>found</i> is the share of those frames in which "
            "its slot overlaps it with IoU &ge; 0.5; IDF1 scores identity over the whole "
            "video (a slot that follows the other animal for part of it loses); an ID switch "
            "is a frame in which an animal is matched (IoU &ge; 0.5, frame by frame) to "
            "another slot than at its previous match.</p>"
            f"<p class='headline'>All test videos: mask IoU <b>{_fmt(_value(m, 'mask_IoU'))}</b>"
            f", IDF1 <b>{_fmt(_value(m, 'IDF1'))}</b>, ID switches "
            f"<b>{_fmt(_value(m, 'ID_switches'), 0)}</b>, found "
            f"<b>{_fmt(_value(m, 'mask_found'))}</b> over "
            f"{_fmt(_value(m, 'mask_frames'), 0)} frames</p>"
        )
        out.append(
            _table(
                ["video", "frames", "mask IoU", "IDF1", "ID switches"],
                [
                    [
                        _e(v),
                        _fmt(_value(m, f"mask_frames/{v}"), 0),
                        _fmt(_value(m, f"mask_IoU/{v}")),
                        _fmt(_value(m, f"IDF1/{v}")),
                        _fmt(_value(m, f"ID_switches/{v}"), 0),
                    ]
                    for v in videos
                ],
            )
        )
        rows = []
        for v in videos:
            sel = m[m["metric"] == f"mask_IoU_agent/{v}"]
            for agent in sel["behaviour"].dropna():
                rows.append(
                    [
                        _e(v),
                        _e(agent),
                        _fmt(_value(m, f"mask_slot/{v}", agent), 0),
                        _fmt(_value(m, f"mask_IoU_agent/{v}", agent)),
                        _fmt(_value(m, f"mask_found/{v}", agent)),
                    ]
                )
        out.append(
            "<h3>Per ground-truth animal</h3>"
            + _table(["video", "animal (masks_gt id)", "mask slot", "mask IoU", "found"], rows)
        )
    else:
        out.append(
            "<p>No test video has ground-truth masks (masks_gt): mask IoU and identities are "
            "not scored. The segment stage's own checks follow.</p>"
        )
    for q in quality:
        out.append(f"<h3>Segment stage checks: {_e(q.video_id)}</h3>")
        if q.warning:
            out.append(f"<p class='note'>{_e(q.warning)}</p>")
        elif q.checked:
            out.append("<p>The segment stage's quality checks found nothing wrong.</p>")
        else:
            out.append("<p>No quality table from the segment stage.</p>")
        if q.sheet is not None:
            figures[f"sheet_{q.video_id}"] = q.sheet
            out.append(
                "<figure>"
                + _img(q.sheet, f"contact sheet of {q.video_id}")
                + "<figcaption>Contact sheet (segment/"
                + _e(q.video_id)
                + ".sheet.png): evenly spaced frames and the worst ones, with each mask's "
                "outline and slot</figcaption></figure>"
            )
        else:
            out.append("<p>No contact sheet (the segment method drew none).</p>")
    return "".join(out), figures


def comparison_table(results: Mapping[str, pd.DataFrame]) -> str:
    """Result sets side by side: MAP, per-behaviour AP and %-MSE (HTML table)."""
    behaviours: list[str] = []
    reg_names: list[str] = []
    for m in results.values():
        for b in m.loc[m["metric"] == "AP_mean", "behaviour"].dropna():
            if b != OTHER and b not in behaviours:
                behaviours.append(b)
        for n in _regression_names(m):
            if n not in reg_names:
                reg_names.append(n)
    header = [
        "result set",
        "MAP",
        *[f"AP {b}" for b in behaviours],
        "macro F1",
        *[f"%-MSE {n}" for n in reg_names],
    ]
    rows = []
    for label, m in results.items():
        rows.append(
            [
                _e(label),
                _pm(_value(m, "MAP_mean"), _value(m, "MAP_std")),
                *[_pm(_value(m, "AP_mean", b), _value(m, "AP_std", b)) for b in behaviours],
                _pm(_value(m, "F1_macro_mean"), _value(m, "F1_macro_std")),
                *[_fmt(_value(m, f"pct_mse/{n}"), 4) for n in reg_names],
            ]
        )
    return _table(header, rows)


MAX_PREDICTION_ETHOGRAMS = 20
"""Prediction-only ethograms shown in the report; the rest are only beside it."""


def _prediction_ethograms_section(data: ReportData, seed_note: str) -> str:
    shown = list(data.prediction_ethograms.items())[:MAX_PREDICTION_ETHOGRAMS]
    more = len(data.prediction_ethograms) - len(shown)
    text = (
        f"<h3>Ethograms of videos without labels: prediction{seed_note}</h3>"
        f"<p>Hard predictions: {_e(data.decision)}. Each picture is also "
        "<code>&lt;video&gt;.ethogram.png</code> beside this report"
        + (f"; {more} more are only there" if more > 0 else "")
        + ".</p>"
    )
    return text + "".join(
        f"<figure>{_img(png, f'ethogram of {vid}')}<figcaption>{_e(vid)}</figcaption></figure>"
        for vid, png in shown
    )


_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}th{background:#f3f3f3}img{max-width:100%}
.headline{font-size:1.1em}.note{color:#7a4b00}figure{display:inline-block;margin:0.5em}
figcaption{font-size:0.85em;color:#555}
"""


def render_report(data: ReportData) -> tuple[str, dict[str, bytes]]:
    """The report as an HTML string, and its figures as ``{name: PNG bytes}``."""
    figures: dict[str, bytes] = {}
    parts = [f"<h1>{_e(data.title)}</h1>"]
    parts += [f"<p class='note'>{_e(n)}</p>" for n in data.notes]
    m = data.metrics
    seed_note = f" (seed {_e(data.figure_seed)})" if data.figure_seed is not None else ""

    if data.comparison:
        parts.append("<h2>Comparison</h2>" + comparison_table(data.comparison))
    if m is not None and (m["metric"] == "MAP").any():
        parts.append(
            "<h2>Behaviour classification</h2>"
            + _classification_section(m, data.behaviours)
            + f"<p>Hard predictions (F1, bouts, ethogram): {_e(data.decision)}.</p>"
        )
    if data.bout_scores is not None and len(data.bout_scores):
        parts.append(_bouts_section(data.bout_scores, seed_note))
    if data.pr_curves:
        figures["pr_curves"] = pr_figure(data.pr_curves)
        parts.append(
            f"<h3>Precision-recall{seed_note}</h3>" + _img(figures["pr_curves"], "PR curves")
        )
    if data.confusion is not None:
        figures["confusion"] = confusion_figure(data.confusion, data.behaviours)
        parts.append(
            f"<h3>Confusion matrix{seed_note}</h3>" + _img(figures["confusion"], "confusion matrix")
        )
    if data.ethograms:
        figures["ethogram"] = ethogram_figure(data.ethograms, data.behaviours)
        parts.append(
            f"<h3>Ethogram: ground truth against prediction{seed_note}</h3>"
            + _img(figures["ethogram"], "ethogram")
        )
    if data.prediction_ethograms:
        parts.append(_prediction_ethograms_section(data, seed_note))
    if m is not None and _regression_names(m):
        parts.append(
            "<h2>Keypoint regression</h2><p>Linear regression without bias from each input set "
            "to the ground-truth keypoints, fitted on train frames, scored on test frames; "
            "%-MSE = 100 &times; mean squared error in coordinates divided by the frame width "
            "and height.</p>" + _regression_section(m)
        )
    if data.masks or (m is not None and _mask_videos(m)):
        section, sheets = _masks_section(m, data.masks)
        figures.update(sheets)
        parts.append(section)
    if data.stills:
        figs = []
        for i, (caption, image) in enumerate(data.stills):
            png = _image_png(image)
            figures[f"still_{i}"] = png
            figs.append(
                f"<figure>{_img(png, caption)}<figcaption>{_e(caption)}</figcaption></figure>"
            )
        parts.append("<h2>Discovered keypoints</h2>" + "".join(figs))
    if data.history is not None and len(data.history):
        figures["discovery_loss"] = loss_figure(data.history)
        parts.append(
            "<h2>Keypoint discovery training loss</h2>"
            + _img(figures["discovery_loss"], "discovery loss")
        )
    body = "\n".join(parts)
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{_e(data.title)}</title><style>{_STYLE}</style></head>"
        f"<body>\n{body}\n</body></html>\n"
    )
    return page, figures


def write_report(
    path: str | Path, data: ReportData, figures_dir: str | Path | None = None
) -> list[Path]:
    """Write the report (and, with ``figures_dir``, each figure as ``<name>.png``) atomically.

    Returns
    -------
    list of Path
        Every file written, the report first.
    """
    from pipeline.store import atomic_write_bytes

    page, figures = render_report(data)
    written = [atomic_write_bytes(path, page.encode("utf-8"))]
    if figures_dir is not None:
        for name, png in figures.items():
            written.append(atomic_write_bytes(Path(figures_dir) / f"{name}.png", png))
    return written
