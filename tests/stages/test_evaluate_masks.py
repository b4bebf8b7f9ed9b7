"""The evaluate stage's mask section: segment masks against masks_gt, and the report's masks part.

A tiny synthetic project (``bkind synth``: two identical mice, 90 frames of 96 x 96 px, one
train and one test video) runs the real segment stage, then evaluate without keypoints or
labels (so discovery and classification are skipped).
"""

from __future__ import annotations

import base64
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from bkind.project import Runner, load_project
from evaluation.identity import mask_metrics, pooled_mask_metrics
from evaluation.metrics import headline
from evaluation.synth import SynthConfig, make_dataset
from pipeline.masks import masks_table, read_masks
from pipeline.store import read_table

TINY = SynthConfig(agents=2, frames=90, videos=2, width=96, height=96, seed=3)
TEST_VIDEO = "synth01"
MASK_METRICS = ("mask_", "IDF1", "ID_switches")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The synthetic dataset, written once (its project.yaml lists masks_gt)."""
    return make_dataset(tmp_path_factory.mktemp("synth"), TINY).parent


def _project(dataset: Path, root: Path, masks_gt: bool = True) -> Path:
    """A copy of the dataset whose project skips discovery and classification."""
    shutil.copytree(dataset, root, dirs_exist_ok=True)
    path = root / "project.yaml"
    project = yaml.safe_load(path.read_text())
    for v in project["videos"]:
        v.pop("labels", None)
        if not masks_gt:
            v.pop("masks_gt", None)
    project["stages"] = {"evaluate": {"keypoints": False, "regression": False}}
    path.write_text(yaml.safe_dump(project, sort_keys=False))
    return path


def _run(path: Path):
    project = load_project(path)
    Runner(project).run()
    evaluate = project.workdir / "evaluate"
    return read_table(evaluate / "metrics.parquet").to_pandas(), (evaluate / "report.html")


def _value(metrics, metric: str, behaviour: str | None = None) -> float:
    sel = metrics[metrics["metric"] == metric]
    sel = sel[sel["behaviour"].isna()] if behaviour is None else sel[sel["behaviour"] == behaviour]
    assert len(sel) == 1, f"{metric} / {behaviour}: {len(sel)} rows"
    return float(sel["value"].iloc[0])


def _gt_path(root: Path, video: str = TEST_VIDEO) -> Path:
    return root / "gt" / f"{video}.masks.parquet"


def _write_gt(path: Path, video: str, frames, maps) -> None:
    pq.write_table(masks_table(video, [int(f) for f in frames], list(maps)), path)


def test_masks_are_scored_and_an_identity_swap_is_found(dataset, tmp_path):
    path = _project(dataset, tmp_path)
    metrics, report = _run(path)
    assert (metrics.loc[metrics["metric"].str.startswith(MASK_METRICS), "split"] == "test").all()
    iou, idf1 = _value(metrics, f"mask_IoU/{TEST_VIDEO}"), _value(metrics, f"IDF1/{TEST_VIDEO}")
    assert 0.5 < iou <= 1.0
    assert idf1 >= 0.95
    assert _value(metrics, f"ID_switches/{TEST_VIDEO}") == 0
    assert _value(metrics, f"mask_frames/{TEST_VIDEO}") == TINY.frames
    # one video: the pooled figures are its own
    assert headline(metrics, "mask_IoU") == pytest.approx(iou)
    assert headline(metrics, "IDF1") == pytest.approx(idf1)
    for agent in ("1", "2"):
        assert 0.5 < _value(metrics, f"mask_IoU_agent/{TEST_VIDEO}", agent) <= 1.0
        assert _value(metrics, f"mask_found/{TEST_VIDEO}", agent) >= 0.95
    slots = {_value(metrics, f"mask_slot/{TEST_VIDEO}", a) for a in ("1", "2")}
    assert slots == {1.0, 2.0}
    # the train video is not scored
    assert not metrics["metric"].str.endswith("/synth00").any()
    html = report.read_text()
    assert "Masks and identities" in html and "Per ground-truth animal" in html
    assert f"<td>{TEST_VIDEO}</td><td>{TINY.frames}</td><td>{iou:.3f}</td>" in html

    # Swap the two ground-truth identities half-way: the masks_gt file changed, so evaluate
    # (and only evaluate) runs again, and identity scores fall.
    frames, maps = read_masks(_gt_path(tmp_path))
    half = len(frames) // 2
    maps[half:] = np.where(maps[half:] == 1, 2, np.where(maps[half:] == 2, 1, maps[half:]))
    _write_gt(_gt_path(tmp_path), TEST_VIDEO, frames, maps)
    assert [s.name for s, _, _ in Runner(load_project(path)).plan()] == ["evaluate"]
    swapped, _ = _run(path)
    assert _value(swapped, f"IDF1/{TEST_VIDEO}") < 0.7 < idf1
    assert _value(swapped, f"ID_switches/{TEST_VIDEO}") >= 1
    assert _value(swapped, f"mask_IoU/{TEST_VIDEO}") < iou


def test_sparse_unordered_masks_gt_of_several_videos_is_scored_on_its_frames(dataset, tmp_path):
    path = _project(dataset, tmp_path)
    frames, maps = read_masks(_gt_path(tmp_path))
    keep = np.arange(0, len(frames), 3)[::-1]  # every third frame, last first
    # plus the frame just past the video's end (a warning on input, not scored) and another
    # video's rows in the same file
    beyond = np.concatenate([frames[keep], [TINY.frames]])
    sparse = masks_table(TEST_VIDEO, beyond.tolist(), [*maps[keep], maps[0]])
    other = masks_table("elsewhere", [0, 1], [maps[0], maps[1]])
    pq.write_table(pa.concat_tables([other, sparse]), _gt_path(tmp_path))
    metrics, report = _run(path)
    assert _value(metrics, f"mask_frames/{TEST_VIDEO}") == len(keep)
    # the same figure as scoring those frames directly against the segment masks
    workdir = load_project(path).workdir
    pred_frames, pred = read_masks(workdir / "segment" / f"{TEST_VIDEO}.masks.parquet")
    order = np.sort(frames[keep])
    direct = mask_metrics(
        list(zip(order, pred[order], strict=True)), list(zip(order, maps[order], strict=True)), 2
    )
    assert _value(metrics, f"mask_IoU/{TEST_VIDEO}") == pytest.approx(direct.mean_iou)
    assert _value(metrics, f"IDF1/{TEST_VIDEO}") == pytest.approx(direct.idf1)
    assert f"(90..90) lie beyond its last frame {TINY.frames - 1}: not scored" in report.read_text()


def test_without_masks_gt_there_are_no_mask_rows_but_the_report_shows_the_sheet(dataset, tmp_path):
    path = _project(dataset, tmp_path, masks_gt=False)
    metrics, report = _run(path)
    assert not metrics["metric"].str.startswith(MASK_METRICS).any()
    html = report.read_text()
    assert "Masks and identities" in html and "No test video has ground-truth masks" in html
    assert f"Segment stage checks: {TEST_VIDEO}" in html
    assert "Segment stage checks: synth00" not in html  # test videos only
    sheet = (load_project(path).workdir / "segment" / f"{TEST_VIDEO}.sheet.png").read_bytes()
    found = re.search(
        rf'alt="contact sheet of {TEST_VIDEO}" src="data:image/png;base64,([^"]+)"', html
    )
    assert found and base64.b64decode(found.group(1)) == sheet
    # the segment stage's quality verdict is shown (a warning line or that nothing is wrong)
    assert any(
        words in html
        for words in ("quality checks found nothing wrong", "masks look wrong", "may be swapped")
    )


def test_report_shows_the_segment_quality_warning(dataset, tmp_path):
    from stages.evaluate import mask_quality

    path = _project(dataset, tmp_path, masks_gt=False)
    project = load_project(path)
    Runner(project).run()
    # An animal lost in a third of the frames: the segment stage's warning line.
    quality = project.workdir / "segment" / f"{TEST_VIDEO}.quality.parquet"
    table = pq.read_table(quality)
    found = table.column("found").to_numpy().copy()
    found[1] = 0.6
    pq.write_table(
        table.set_column(table.schema.get_field_index("found"), "found", [found]), quality
    )
    (shown,) = mask_quality(project.workdir, list(project.videos))
    assert shown.video_id == TEST_VIDEO and shown.checked and shown.sheet is not None
    assert "animal 1 was not found in 40% of frames" in shown.warning
    from evaluation.report import ReportData, render_report

    page, figures = render_report(ReportData(masks=[shown]))
    assert "animal 1 was not found in 40% of frames" in page
    assert figures == {f"sheet_{TEST_VIDEO}": shown.sheet}


def test_found_share_and_pooled_figures():
    gt = np.zeros((10, 8, 8), np.uint8)
    gt[:, 0:2, 0:2] = 1
    gt[:, 5:7, 5:7] = 2
    pred = gt.copy()
    pred[5:][gt[5:] == 2] = 0  # agent 2 lost in the second half
    m = mask_metrics(list(enumerate(pred)), list(enumerate(gt)), 2)
    assert m.present == {1: 10, 2: 10}
    assert m.found == {1: 1.0, 2: 0.5}
    swapped = np.where(gt == 1, 2, np.where(gt == 2, 1, 0)).astype(np.uint8)
    swapped[5:] = gt[5:]
    s = mask_metrics(list(enumerate(swapped)), list(enumerate(gt)), 2)
    pooled = pooled_mask_metrics([m, s])
    assert pooled["frames"] == 20
    assert pooled["ID_switches"] == m.id_switches + s.id_switches == 2
    assert pooled["mask_IoU"] == pytest.approx((m.mean_iou + s.mean_iou) / 2)
    idtp = m.idtp + s.idtp
    assert pooled["IDF1"] == pytest.approx(
        2 * idtp / (2 * idtp + m.idfp + s.idfp + m.idfn + s.idfn)
    )
    assert pooled["found"] == pytest.approx((1.5 + 1.0) / 4)
    assert np.isnan(pooled_mask_metrics([])["IDF1"])
