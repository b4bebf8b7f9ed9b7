"""The segment stage's mask-quality summary and its warning (issue 15)."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bkind.project import Runner, load_project
from evaluation.identity import mask_metrics
from evaluation.mask_quality import QUALITY_SCHEMA, quality_warning
from pipeline.masks import masks_table
from stages.segment import ABSENT, TRACKS_SCHEMA, UNCERTAIN
from stages.segment.quality import ContactSheet, quality_table
from tests.stages.test_segment import H, W, ellipse_world, run_segment, write_frames, write_project


def resting_world(
    n_frames: int = 90, rest: dict[int, tuple[int, int]] | None = None, seed: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Frames and label maps of two ellipses; agent ``k`` rests during frames ``rest[k]``.

    Outside its rest bout an agent walks: towards its resting spot before it, away after it
    (1.5 px per frame). Default: both rest for the first two thirds.
    """
    rest = rest or {1: (0, 60), 2: (0, 60)}
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 3)
    base = np.clip(160 + 40 * tex, 0, 255)
    frames = np.zeros((n_frames, H, W, 3), np.uint8)
    labels = np.zeros((n_frames, H, W), np.uint8)
    spots = [(40.0, 40.0), (40.0, 90.0)]
    for t in range(n_frames):
        img = base.copy()
        lab = np.zeros((H, W), np.uint8)
        for k, (x, y) in enumerate(spots, start=1):
            r0, r1 = rest.get(k, (0, 0))
            d = 1.5 * (t - r1 + 1 if t >= r1 else (r0 - t if t < r0 else 0))
            m = np.zeros((H, W), np.uint8)
            cx = min(x + d, W - 22)
            cv2.ellipse(m, (round(cx), round(y)), (18, 8), 0, 0, 360, 1, -1)
            inside = (m > 0) & (lab == 0)
            lab[inside] = k
            img[inside] = 70
        img = img + rng.normal(0, 3, (H, W))
        frames[t] = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
        labels[t] = lab
    return frames, labels


def _segment(tmp_path, frames, segment=None):
    video = write_frames(tmp_path / "frames", frames)
    project = write_project(tmp_path, {"v": video}, segment=segment)
    manifest, out = run_segment(project)
    return project, manifest, pq.read_table(out / "v.quality.parquet")


def test_a_normal_video_gives_a_quality_summary_and_no_warning(tmp_path, caplog):
    frames, _ = ellipse_world(n_frames=60)
    with caplog.at_level(logging.WARNING):
        project, manifest, quality = _segment(tmp_path, frames)
    assert quality.schema.equals(QUALITY_SCHEMA)
    q = quality.to_pandas().set_index("agent")
    assert list(q.index) == [0, 1, 2]
    assert (q.frames == 60).all()
    assert q.found.tolist() == [1.0, 1.0, 1.0]
    assert q.loc[0, "merged"] > 0  # they pass each other touching
    assert q.loc[0, "untracked"] == 0 and q.loc[0, "ghost_like"] == 0
    assert "warning" not in manifest["info"]
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    status = [u for u in Runner(load_project(project)).status_table() if u.stage == "segment"]
    assert status[0].label == "fresh"


def test_an_animal_resting_in_the_background_is_warned_about(tmp_path, caplog):
    # Animal 2 sleeps through the whole video: every background sample shows it at its spot,
    # so it is part of the background and never found, while animal 1 walks.
    frames, _ = resting_world(rest={2: (0, 90)})
    with caplog.at_level(logging.WARNING):
        project, manifest, quality = _segment(tmp_path, frames)
    # The segmenter, told of two animals, splits the walking one in two.
    assert quality.to_pandas().merged.tolist() == [1.0, 1.0, 1.0]
    warning = manifest["info"]["warning"]
    assert warning == (
        "video v: masks look wrong: the animals share one blob in 100% of frames - one may be "
        "part of the background and another split in two, or they huddle. Check "
        "segment/v.quality.parquet and the masks; animals that rest can be part of the "
        "background"
    )
    logged = [r.getMessage() for r in caplog.records if r.name == "stages.segment.run"]
    # The agent-count check says it too, in its own words: one blob where two are expected.
    assert logged[-1] == warning and len(logged) == 2
    assert (
        "at most 1 foreground blob(s) in 95% of frames, but the project has agents: 2" in logged[0]
    )
    status = [u for u in Runner(load_project(project)).status_table() if u.stage == "segment"]
    assert status[0].state == "fresh"
    assert status[0].label == f"fresh WARNING: {warning}"


@pytest.mark.parametrize("rest", [(0, 60), (30, 90)])
def test_animals_resting_for_two_thirds_are_found_without_a_warning(tmp_path, rest):
    # They rest at the start or at the end, in most background samples: the background
    # takes the floor under them from the other samples (stages.segment.background._floor).
    frames, labels = resting_world(rest={1: rest, 2: rest})
    _, manifest, quality = _segment(tmp_path, frames)
    gt = tmp_path / "gt.parquet"
    pq.write_table(masks_table("v", list(range(len(labels))), list(labels)), gt)
    m = mask_metrics(tmp_path / "work" / "segment" / "v.masks.parquet", gt, 2)
    assert min(m.iou.values()) >= 0.9 and m.idf1 >= 0.99, m
    assert quality.to_pandas().found.min() == 1.0
    assert "warning" not in manifest["info"], manifest["info"]["warning"]


def _tracks(cx1: np.ndarray, cx2: np.ndarray) -> pa.Table:
    """A tracks table of two agents walking along rows 40 and 90 (NaN: absent)."""
    rows = []
    for t in range(len(cx1)):
        for agent, x, y in ((1, cx1[t], 40.0), (2, cx2[t], 90.0)):
            absent = not np.isfinite(x)
            rows.append(
                {
                    "video_id": "v",
                    "frame": t,
                    "agent": agent,
                    "area": 0 if absent else 400,
                    "x0": -1,
                    "y0": -1,
                    "x1": -1,
                    "y1": -1,
                    "cx": x,
                    "cy": math.nan if absent else y,
                    "angle": 0.0,
                    "major": 30.0,
                    "minor": 15.0,
                    "heading": 0.0,
                    "score": 1.0,
                    "flags": ABSENT if absent else 0,
                }
            )
    return pa.Table.from_pylist(rows, schema=TRACKS_SCHEMA)


def test_a_detection_that_sits_still_while_an_animal_is_seen_untracked_is_a_ghost():
    n = 300  # 10 s at 30 fps
    walk = 20 + 0.8 * np.arange(n)
    still = np.full(n, 60.0)
    moving_untracked = np.full(n, 400.0)  # an animal's area of foreground, no agent on it
    ghost = quality_table("v", _tracks(still, walk), 2, 30.0, 400.0, moving_untracked)
    q = ghost.to_pandas().set_index("agent")
    assert q.loc[1, "ghost_like"] > 0.95 and q.loc[2, "ghost_like"] == 0
    assert q.loc[1, "still_s"] == pytest.approx(10.0)
    assert q.loc[0, "untracked"] == 1.0
    warning = quality_warning("v", ghost)
    assert "animal 1 sits motionless in" in warning and "ghost" in warning
    assert "animal 2" not in warning
    # An animal resting while the other walks (tracked): no foreground where no agent is.
    resting = quality_table("v", _tracks(still, walk), 2, 30.0, 400.0, np.zeros(n))
    assert resting.to_pandas().ghost_like.max() == 0
    assert quality_warning("v", resting) is None
    # Missing in 10% of frames
    gone = walk.copy()
    gone[100:130] = np.nan
    q = quality_table("v", _tracks(gone, walk), 2, 30.0, 400.0, np.zeros(n))
    assert q.to_pandas().found.tolist() == pytest.approx([0.9, 0.9, 1.0])
    assert quality_warning("v", q) == (
        "video v: masks look wrong: animal 1 was not found in 10% of frames. Check "
        "segment/v.quality.parquet and the masks; animals that rest can be part of the "
        "background"
    )
    with pytest.raises(ValueError, match="v: 10 untracked-area values for 300 frames"):
        quality_table("v", _tracks(gone, walk), 2, 30.0, 400.0, np.zeros(10))


def test_stretches_the_relinker_could_not_decide_warn_that_identities_may_be_swapped():
    n = 300
    walk = 20 + 0.8 * np.arange(n)
    tracks = _tracks(walk, walk[::-1].copy())
    flags = tracks.column("flags").to_numpy().copy()
    frame = tracks.column("frame").to_numpy()
    # Two undecided stretches, 20 frames each (both agents flagged, as the relinker does).
    flags[((frame >= 100) & (frame < 120)) | ((frame >= 200) & (frame < 220))] |= UNCERTAIN
    doubtful = tracks.set_column(
        tracks.schema.get_field_index("flags"), "flags", pa.array(flags, pa.int32())
    )
    q = quality_table("v", doubtful, 2, 30.0, 400.0, np.zeros(n)).to_pandas().set_index("agent")
    assert q.uncertain_runs.tolist() == [2, 2, 2]
    assert q.uncertain.tolist() == pytest.approx([40 / 300] * 3)
    assert quality_warning("v", pa.Table.from_pandas(q.reset_index())) == (
        "video v: identities may be swapped: look-alike animals shared a blob and no cue told "
        "them apart afterwards in 2 stretches (13% of frames); their slots may be exchanged "
        "after any of them. The frames carry the UNCERTAIN flag in segment/v.tracks.parquet "
        "and the worst are on segment/v.sheet.png"
    )
    # One short stretch (10 of 300 frames, under 5%) is not worth a warning.
    flags = tracks.column("flags").to_numpy().copy()
    flags[(frame >= 100) & (frame < 110)] |= UNCERTAIN
    brief = tracks.set_column(
        tracks.schema.get_field_index("flags"), "flags", pa.array(flags, pa.int32())
    )
    assert quality_warning("v", quality_table("v", brief, 2, 30.0, 400.0, np.zeros(n))) is None


def test_contact_sheet_keeps_the_worst_and_evenly_spaced_frames():
    sheet = ContactSheet(100, worst=3, regular=3, width=80)
    gray = np.full((60, 160), 120, np.uint8)
    mask = np.ones((10, 20), bool)
    bad = {7: 3.0, 20: 1.0, 31: 5.0, 42: 2.0, 55: 3.0}
    for t in range(100):
        placed = [(1, 10, 30, mask), (2, 100, 30, mask)]
        sheet.offer(t, t, gray, placed, bad.get(t, 0.0))
    # evenly spaced 0, 50, 99; the worst three: 31 (5), then 7 and 55 (3; the earlier first)
    assert sorted(sheet.kept) == [0, 7, 31, 50, 55, 99]
    mapping = np.tile([1, 0], (100, 1))  # the relinker swapped the two slots everywhere
    img = cv2.imdecode(np.frombuffer(sheet.png(mapping, 60, 160), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (2 * 30, 5 * 80, 3)
    # Provisional slot 1 (left) is final agent 2: its outline has agent 2's colour.
    tile = img[:30, :80]
    left = tile[14:22, 4:16].reshape(-1, 3)  # below the caption
    assert (left == (80, 220, 80)).all(axis=1).any() and not (left == (80, 80, 255)).all(
        axis=1
    ).any()


def test_the_segment_stage_writes_a_contact_sheet(tmp_path):
    frames, _ = ellipse_world(n_frames=30)
    _, manifest, _ = _segment(tmp_path, frames)
    path = tmp_path / "work" / "segment" / "v.sheet.png"
    img = cv2.imread(str(path))
    # 4 evenly spaced frames and the 6 worst (merged while they pass), in rows of 5
    assert img is not None and img.shape[1] == 5 * W and img.shape[0] >= 2 * H
    assert "segment/v.sheet.png" in [o["path"] for o in manifest["outputs"]]
