"""The evaluate stage on a toy project with stand-in segment, discover and heatmaps stages."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import torch
import yaml

from pipeline.stage import Artifact, Stage
from pipeline.store import read_table
from stages.classify import STAGE as CLASSIFY
from stages.evaluate import STAGE as EVALUATE
from stages.predict import STAGE as PREDICT
from tests.stages.test_classify import SMALL, TOY_FEATURES, run_stages, write_toy_project

N, SIZE = 400, (64, 48)


@dataclass(frozen=True)
class NoConfig:
    pass


def world(video_id: str, n: int = N):
    """Centroids (n, 2 agents, 2) and headings (n, 2) of two agents, fixed per video."""
    rng = np.random.default_rng(zlib.crc32(video_id.encode()))
    steps = rng.normal(scale=0.8, size=(n, 2, 2)).cumsum(axis=0)
    centre = np.array([[20.0, 24.0], [44.0, 24.0]]) + steps
    centre[..., 0] = np.clip(centre[..., 0], 10, SIZE[0] - 10)
    centre[..., 1] = np.clip(centre[..., 1], 10, SIZE[1] - 10)
    heading = rng.uniform(0, 2 * np.pi, size=2) + rng.normal(scale=0.15, size=(n, 2)).cumsum(0)
    return centre, heading


def body(video_id: str):
    centre, heading = world(video_id)
    u = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return {"nose": centre + 8 * u, "tail": centre - 8 * u, "centre": centre}


def _absent(video_id: str) -> np.ndarray:
    """Frames where agent 2 is not found (test video only)."""
    return np.arange(100, 110) if video_id == "v2" else np.arange(0)


def fake_segment(ctx) -> None:
    centre, heading = world(ctx.video.id)
    angle = (heading + np.pi / 2) % np.pi - np.pi / 2  # orientation, not direction
    rows = []
    for f in range(N):
        for a in (0, 1):
            gone = a == 1 and f in _absent(ctx.video.id)
            nan = np.nan if gone else 1.0
            rows.append(
                (
                    ctx.video.id,
                    f,
                    a + 1,
                    *(centre[f, a] * nan),
                    angle[f, a] * nan,
                    20.0,
                    8.0,
                    int(gone),
                )
            )
    cols = ["video_id", "frame", "agent", "cx", "cy", "angle", "major", "minor", "flags"]
    ctx.write_table("tracks", pd.DataFrame(rows, columns=cols), ctx.video.id)


def fake_heatmaps(ctx) -> None:
    rng = np.random.default_rng(zlib.crc32(ctx.video.id.encode()) + 1)
    parts = body(ctx.video.id)
    rows = []
    for f in range(N):
        for a in (0, 1):
            for k, part in enumerate(("nose", "tail", "centre")):
                x, y = parts[part][f, a] + rng.normal(scale=0.3, size=2)
                if a == 1 and f in _absent(ctx.video.id):
                    x = y = np.nan
                rows.append((ctx.video.id, f, a + 1, k, x, y))
    df = pd.DataFrame(rows, columns=["video_id", "frame", "agent", "keypoint", "x", "y"])
    ctx.write_table("", df, ctx.video.id)


def fake_discover(ctx) -> None:
    steps = np.arange(30)
    ctx.write_table(
        "history", pd.DataFrame({"step": steps, "epoch": steps // 10, "loss": 1 / (1 + steps)})
    )


def _stage(name, run, artifacts, per_video=True, upstream=()):
    return Stage(
        name=name,
        upstream=upstream,
        per_video=per_video,
        config=NoConfig,
        artifacts=artifacts,
        run=f"tests.stages.test_evaluate:{run}",
        code=("tests.stages.test_evaluate",),
    )


TRACKS = pa.schema(
    [("video_id", pa.string()), ("frame", pa.int32()), ("agent", pa.int16())]
    + [(c, pa.float32()) for c in ("cx", "cy", "angle", "major", "minor")]
    + [("flags", pa.int32())]
)
HEAT = pa.schema(
    [
        ("video_id", pa.string()),
        ("frame", pa.int32()),
        ("agent", pa.int16()),
        ("keypoint", pa.int16()),
    ]
    + [("x", pa.float32()), ("y", pa.float32())]
)
HISTORY = pa.schema([("step", pa.int64()), ("epoch", pa.int64()), ("loss", pa.float64())])
STAGES = [
    _stage("segment", "fake_segment", (Artifact("tracks", TRACKS),)),
    _stage(
        "discover",
        "fake_discover",
        (Artifact("history", HISTORY, per_video=False),),
        per_video=False,
    ),
    _stage("heatmaps", "fake_heatmaps", (Artifact("", HEAT),)),
    TOY_FEATURES,
    CLASSIFY,
    PREDICT,
    EVALUATE,
]


def write_gt(root: Path, video_id: str) -> str:
    rng = np.random.default_rng(7)
    parts = body(video_id)
    rows = []
    for f in range(N):
        for a in (0, 1):
            for part in ("nose", "tail"):
                x, y = parts[part][f, a]
                visible = part == "tail" or rng.uniform() > 0.3  # real trackers have holes
                rows.append((video_id, f, a + 1, part, x, y, visible))
    cols = ["video_id", "frame", "agent", "keypoint", "x", "y", "visible"]
    df = pd.DataFrame(rows, columns=cols)
    df.loc[~df.visible, ["x", "y"]] = np.nan
    path = root / "gt" / f"{video_id}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(path)
    return f"gt/{video_id}.parquet"


def project(root: Path, gt=True, labelled=None, behaviour_names=None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    extra = {v: {"keypoints_gt": write_gt(root, v)} for v in ("v0", "v1", "v2")} if gt else {}
    path = write_toy_project(
        root,
        n=N,
        classify={**SMALL, "epochs": 2},
        labelled=labelled,
        extra_video_keys=extra,
        frame_size=SIZE,
    )
    data = yaml.safe_load(path.read_text())
    data["stages"]["evaluate"] = {"stills": 2}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    if behaviour_names:
        for v in ("v0", "v1", "v2"):
            p = root / "labels" / f"{v}.parquet"
            df = pd.read_parquet(p)
            df["behavior"] = df["behavior"].map(behaviour_names)
            df.to_parquet(p)
    return path


def test_evaluate_scores_classifier_and_regression(tmp_path):
    torch.set_num_threads(1)
    evil = "<script>alert(1)</script>"
    path = project(tmp_path, behaviour_names={"up": evil, "down": "down"})
    run_stages(path, STAGES)
    out = tmp_path / "work" / "evaluate"
    m = read_table(out / "metrics.parquet", EVALUATE.artifact("metrics").spec).to_pandas()
    assert set(m.split) == {"test"}
    maps = m[m.metric == "MAP"]
    assert sorted(maps.seed) == [1, 2] and maps.value.between(0, 1).all()
    assert set(m[m.metric == "AP_mean"].behaviour) == {evil, "down", "other"}

    def value(metric, behaviour=None):
        sel = m[
            (m.metric == metric)
            & (m.behaviour.isna() if behaviour is None else m.behaviour == behaviour)
        ]
        return sel.value.item()

    kp, cen, ell = (
        value("pct_mse/keypoints"),
        value("pct_mse/mask_centroid"),
        value("pct_mse/mask_ellipse"),
    )
    # the keypoints carry the heading; the masks (centroid, unsigned orientation) do not
    assert kp < 0.01 and cen > 0.1 and ell > 0.1 and kp < 0.05 * min(cen, ell)
    assert value("pct_mse/keypoints+centroid") < 0.01
    assert value("pixel_error/keypoints") < 1.0
    assert value("regression_dropped_frames/keypoints") == 10
    assert value("regression_dropped_frames/mask_ellipse") == 10
    # every nose hole is left out of the score, no whole frame is dropped for it
    gt = pd.read_parquet(tmp_path / "gt" / "v2.parquet").query("keypoint == 'nose'")
    n_nose = (gt.x.notna() & ~gt.frame.between(100, 109)).sum()
    n_tail = 2 * (N - 10)
    assert value("regression_points/keypoints") == n_nose + n_tail
    assert np.isfinite(value("pct_mse_part/keypoints", "nose"))

    page = (out / "report.html").read_text()
    assert "<script" not in page and "&lt;script&gt;" in page
    assert 'src="http' not in page
    assert len(re.findall(r'src="data:image/png;base64,', page)) >= 6
    assert "mask_ellipse" in page and "Keypoint discovery training loss" in page
    assert (out / "figures" / "ethogram.png").is_file() and (
        out / "figures" / "still_1.png"
    ).is_file()
    manifest = yaml.safe_load((out / "manifest.json").read_text())
    assert manifest["info"]["MAP_mean"] == pytest.approx(value("MAP_mean"))

    # Bouts of every video (first seed), as a table and as CSV, and bout-level scores.
    bouts = pd.read_parquet(out / "bouts.parquet")
    pd.testing.assert_frame_equal(pd.read_csv(out / "bouts.csv"), bouts, check_dtype=False)
    assert set(bouts.video_id) == {"v0", "v1", "v2"} and "other" not in set(bouts.behaviour)
    assert (bouts.stop > bouts.start).all() and bouts.mean_probability.between(0, 1).all()
    assert sorted(m[m.metric == "bout_F1"].seed.unique()) == [1, 2]
    assert 0 <= value("bout_F1_macro_mean") <= 1
    assert "Bouts (seed 1)" in page and "the most probable behaviour (argmax)" in page


def test_post_processing_and_thresholds_change_the_decisions_not_the_ranking(tmp_path):
    torch.set_num_threads(1)
    path = project(tmp_path, gt=False)
    run_stages(path, STAGES)
    out = tmp_path / "work" / "evaluate"

    def read():
        m = pd.read_parquet(out / "metrics.parquet")
        pick = lambda metric: m[(m.metric == metric) & (m.seed == 1)].set_index("behaviour").value  # noqa: E731
        return pick("AP"), pick("F1"), pd.read_parquet(out / "bouts.parquet")

    ap, f1, bouts = read()
    data = yaml.safe_load(path.read_text())
    data["stages"]["evaluate"]["min_bout"] = 40  # longer than any toy bout: few remain
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    run_stages(path, STAGES)  # evaluate alone re-runs
    ap2, f1_2, bouts2 = read()
    pd.testing.assert_series_equal(ap2, ap)  # the probabilities are unchanged
    assert not np.allclose(f1_2.to_numpy(), f1.to_numpy(), equal_nan=True)
    assert len(bouts2) < len(bouts) and ((bouts2.stop - bouts2.start) >= 40).all()
    assert "bouts shorter than 40 frames" in (out / "report.html").read_text()

    data["stages"]["evaluate"]["min_bout"] = 1
    data["stages"]["classify"]["validation"] = 0.25
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    run_stages(path, STAGES)  # classify chooses thresholds; evaluate applies them
    assert len(pd.read_parquet(tmp_path / "work" / "classify" / "thresholds.parquet")) == 2 * 3
    assert "(chosen on classify" in (out / "report.html").read_text()


@pytest.mark.parametrize("match", [True, False])
def test_gt_agents_are_matched_to_each_videos_mask_slots(tmp_path, match):
    """The test video's GT numbers the animals the other way round from its mask slots."""
    torch.set_num_threads(1)
    path = project(tmp_path)
    gt = tmp_path / "gt" / "v2.parquet"
    df = pd.read_parquet(gt)
    df["agent"] = df["agent"].map({1: 2, 2: 1})
    df.to_parquet(gt)
    data = yaml.safe_load(path.read_text())
    data["stages"]["evaluate"]["match_agents"] = match
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    run_stages(path, STAGES)
    m = read_table(
        tmp_path / "work" / "evaluate" / "metrics.parquet", EVALUATE.artifact("metrics").spec
    ).to_pandas()
    kp = m[(m.metric == "pct_mse/keypoints") & m.behaviour.isna()].value.item()
    cen = m[(m.metric == "pct_mse/mask_centroid") & m.behaviour.isna()].value.item()
    if match:
        assert kp < 0.01  # as with consistent numbering
        report = (tmp_path / "work" / "evaluate" / "report.html").read_text()
        assert (
            "v2: ground-truth agents matched to mask slots (1 -&gt; slot 2, 2 -&gt; slot 1"
            in report
        )
    else:
        assert kp > 1.0 and cen > 1.0  # the regression predicts the other animal


def test_more_gt_agents_than_slots_are_not_matched_and_the_report_says_so(tmp_path):
    torch.set_num_threads(1)
    path = project(tmp_path)
    for v in ("v0", "v1", "v2"):
        gt = tmp_path / "gt" / f"{v}.parquet"
        df = pd.read_parquet(gt)
        third = df[df.agent == 1].assign(agent=3, x=lambda d: d.x + 3.0)  # a third animal
        pd.concat([df, third]).to_parquet(gt)
    run_stages(path, STAGES)
    report = (tmp_path / "work" / "evaluate" / "report.html").read_text()
    assert "ground-truth agents (3: 1, 2, 3) outnumber the 2 mask slots: not matched" in report
    assert "matched to mask slots (" not in report


def test_match_gt_agents_votes_by_nearest_centroid():
    from evaluation.regression import match_gt_agents

    frames = np.arange(20)
    gt = pd.DataFrame(
        {
            "frame": np.repeat(frames, 2),
            "agent": np.tile(["a", "b"], 20),
            "x": np.tile([90.0, 10.0], 20),
            "y": np.tile([5.0, 5.0], 20),
        }
    )
    tracks = pd.DataFrame(
        {
            "frame": np.repeat(frames, 3),
            "agent": np.tile([1, 2, 3], 20),
            "cx": np.tile([12.0, 50.0, 88.0], 20),
            "cy": np.tile([5.0, 5.0, 5.0], 20),
        }
    )
    tracks.loc[(tracks.frame < 4) & (tracks.agent == 3), "cx"] = np.nan  # slot 3 missing
    m = match_gt_agents(gt, tracks, [1, 2, 3])
    assert m.slot_of == {"a": 3, "b": 1}
    assert m.agreement == pytest.approx((16 + 20) / 40)  # a votes slot 2 while 3 is missing
    with pytest.raises(ValueError, match="3 ground-truth agents.*2 mask slots"):
        match_gt_agents(gt.assign(agent=np.tile(["a", "b", "c", "a"], 10)), tracks, [1, 2])


def test_evaluate_without_ground_truth_says_what_it_skipped(tmp_path):
    path = project(tmp_path, gt=False, labelled={0, 1})
    run_stages(path, STAGES)
    out = tmp_path / "work" / "evaluate"
    m = read_table(out / "metrics.parquet").to_pandas()
    assert len(m) == 0
    page = (out / "report.html").read_text()
    assert "test video v2 has no labels" in page
    assert "keypoint regression needs ground-truth keypoints" in page
    assert "Discovered keypoints" in page  # stills need no ground truth


def fake_heatmaps_whole_frame(ctx) -> None:
    """``masking: none``: the six keypoints of both animals belong to agent 0, the frame."""
    rng = np.random.default_rng(zlib.crc32(ctx.video.id.encode()) + 2)
    parts = body(ctx.video.id)
    rows = []
    for f in range(N):
        for k, (a, part) in enumerate((a, p) for a in (0, 1) for p in ("nose", "tail", "centre")):
            x, y = parts[part][f, a] + rng.normal(scale=0.3, size=2)
            rows.append((ctx.video.id, f, 0, k, x, y))
    df = pd.DataFrame(rows, columns=["video_id", "frame", "agent", "keypoint", "x", "y"])
    ctx.write_table("", df, ctx.video.id)


def test_whole_frame_keypoints_keep_agent_0_and_each_input_column_once(tmp_path, monkeypatch):
    """B-KinD's agent 0 is not a mask slot: renumbering the slots must leave it alone.

    It used to become NaN, and as NaN != NaN every row added a ``(nan, k)`` column: the design
    matrix held each keypoint column once per row (thousands of copies).
    """
    import evaluation.regression as regression

    torch.set_num_threads(1)
    shapes = {}

    class Spy(regression.KeypointRegression):
        # The stage fits on the train frames and scores the test frames in chunks.
        def __init__(self, x_train, y_train, parts, *, name="inputs"):
            shapes[name] = [x_train.shape, (0, None)]
            super().__init__(x_train, y_train, parts, name=name)

        def score(self, x_test, y_test, size):
            n, _ = shapes[self.name][1]
            shapes[self.name][1] = (n + x_test.shape[0], x_test.shape[1])
            return super().score(x_test, y_test, size)

    monkeypatch.setattr(regression, "KeypointRegression", Spy)
    stages = [
        *STAGES[:2],
        _stage("heatmaps", "fake_heatmaps_whole_frame", (Artifact("", HEAT),)),
        *STAGES[3:],
    ]
    run_stages(project(tmp_path), stages)
    # 6 keypoints of agent 0, x and y each: 12 columns, one per (agent, keypoint, coordinate)
    assert shapes["keypoints"] == [(2 * N, 12), (N, 12)]
    assert shapes["keypoints+centroid"] == [(2 * N, 16), (N, 16)]
    m = read_table(tmp_path / "work" / "evaluate" / "metrics.parquet").to_pandas()
    kp = m[(m.metric == "pct_mse/keypoints") & m.behaviour.isna()].value.item()
    assert kp < 0.01


def test_keypoint_matrix_refuses_a_repeated_or_missing_column():
    from evaluation.regression import keypoint_matrix

    pts = pd.DataFrame({"frame": [0, 0], "agent": [0, 0], "keypoint": [0, 1], "x": 1.0, "y": 2.0})
    with pytest.raises(ValueError, match=r"input column \(0, 1\) appears twice"):
        keypoint_matrix(pts, np.arange(1), (10, 10), columns=[(0, 0), (0, 1), (0, 1)])
    with pytest.raises(ValueError, match="has no agent or keypoint"):
        keypoint_matrix(pts, np.arange(1), (10, 10), columns=[(0, 0), (np.nan, 1)])
