import base64
import re
import warnings

import numpy as np
import pandas as pd

from evaluation.metrics import confusion, metrics_frame, pr_curve, score_seeds
from evaluation.regression import keypoint_regression
from evaluation.report import Ethogram, ReportData, comparison_table, render_report, write_report

EVIL = "<script>alert(1)</script>"
BEHAVIOURS = [EVIL, "mount", "other"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _data(**kw):
    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, size=300)
    probs = {s: 0.5 * np.eye(3)[y] + 0.5 * rng.dirichlet(np.ones(3), size=300) for s in (42, 43)}
    metrics = score_seeds(y, probs, BEHAVIOURS)
    x = rng.uniform(size=(200, 4))
    gt = x @ rng.normal(size=(4, 4))
    reg = keypoint_regression(x[:100], gt[:100], x[100:], gt[100:] + 0.01, (64, 48), ["nose", EVIL])
    metrics = metrics_frame(pd.concat([metrics, metrics_frame(reg.as_rows("keypoints"))]))
    history = pd.DataFrame({"step": np.arange(20), "loss": np.linspace(1, 0.2, 20)})
    still = np.zeros((32, 48, 3), np.uint8)
    still[10:20, 10:20] = 255
    base = dict(
        title=f"project {EVIL}",
        metrics=metrics,
        behaviours=BEHAVIOURS,
        figure_seed=42,
        pr_curves={b: pr_curve(y, probs[42], BEHAVIOURS, b) for b in BEHAVIOURS},
        confusion=confusion(y, probs[42], BEHAVIOURS),
        ethograms=[Ethogram(f"vid<{EVIL}>", np.arange(300), y, probs[42].argmax(1))],
        stills=[(f"frame 3 of {EVIL}", still)],
        history=history,
        notes=[f"note {EVIL}"],
    )
    base.update(kw)
    return ReportData(**base), metrics


def test_report_escapes_user_strings_and_is_self_contained():
    data, metrics = _data()
    page, figures = render_report(data)
    assert "<script" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "http://" not in page and "https://" not in page
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    for s in srcs:
        assert base64.b64decode(s.split(",", 1)[1]).startswith(PNG_MAGIC)
    assert set(figures) == {"pr_curves", "confusion", "ethogram", "still_0", "discovery_loss"}
    assert all(png.startswith(PNG_MAGIC) for png in figures.values())


def test_report_shows_the_metrics():
    data, metrics = _data()
    page, _ = render_report(data)
    sel = metrics[(metrics.metric == "MAP_mean")].value.item()
    std = metrics[(metrics.metric == "MAP_std")].value.item()
    assert f"{sel:.3f} &plusmn; {std:.3f}" in page
    pct = metrics[metrics.metric == "pct_mse/keypoints"].value.item()
    assert f"{pct:.4f}" in page and "%-MSE per body part" in page
    assert "over 2 seeds" in page


def test_report_sections_are_optional():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        page, figures = render_report(ReportData(notes=["no ground truth: nothing to score"]))
    assert "nothing to score" in page and figures == {}
    assert "Behaviour classification" not in page and "<img" not in page


def test_comparison_table_side_by_side(tmp_path):
    _, m1 = _data()
    m2 = m1.copy()
    m2.loc[m2.metric == "MAP_mean", "value"] = 0.123
    table = comparison_table({"GT keypoints": m1, "B-KinD <multi>": m2})
    assert "B-KinD &lt;multi&gt;" in table and "0.123" in table
    assert table.count("<tr>") == 3  # header + two result sets
    data, _ = _data(comparison={"GT keypoints": m1, "B-KinD-multi": m2})
    written = write_report(tmp_path / "report.html", data, figures_dir=tmp_path / "fig")
    assert written[0].read_text().startswith("<!DOCTYPE html>")
    assert (tmp_path / "fig" / "confusion.png").read_bytes().startswith(PNG_MAGIC)
    assert "Comparison" in written[0].read_text()


def test_prediction_only_ethograms_have_one_bar_and_a_section_of_their_own(monkeypatch):
    import evaluation.report as report
    from evaluation.report import ethogram_figure

    behaviours = ["a", "b", "other"]
    frames = np.arange(50)
    eth = Ethogram("<new>", frames, None, np.where(frames < 20, 0, 2))
    png = ethogram_figure([eth], behaviours)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    drawn = []
    monkeypatch.setattr(report, "_png", lambda fig: drawn.append(fig) or b"")
    ethogram_figure([eth, Ethogram("v", frames, eth.prediction, eth.prediction)], behaviours)
    axes = drawn[0].axes
    ticks = [[t.get_text() for t in ax.get_yticklabels()] for ax in axes]
    assert ticks == [["predicted"], ["truth", "predicted"]]  # one bar without ground truth
    assert axes[0].images[0].get_array().shape == (1, 50)

    monkeypatch.setattr(report, "MAX_PREDICTION_ETHOGRAMS", 2)
    data = ReportData(
        prediction_ethograms={"<new>": png, "x": png, "y": png},
        figure_seed=3,
        decision="the most probable behaviour (argmax)",
    )
    page, figures = render_report(data)
    assert "Ethograms of videos without labels: prediction (seed 3)" in page
    assert "1 more are only there" in page and "&lt;new&gt;" in page and "<new>" not in page
    assert len(re.findall(r'src="data:image/png;base64,', page)) == 2
    assert not figures  # already written beside the report by the caller
