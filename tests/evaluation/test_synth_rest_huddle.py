"""Opt-in synthetic behaviours for footage a background model finds hard (issue 15).

Resting thirds (every animal holds its pose) and a huddle (every animal pressed together),
with the default output of every seed unchanged.
"""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evaluation.synth import SynthConfig, SynthConfigError, make_dataset
from evaluation.synth.behaviour import OTHER
from evaluation.synth.world import M, World


def _pixels(png: bytes) -> bytes:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    return repr((image.shape, str(image.dtype))).encode() + image.tobytes()


def _digest(folder) -> str:
    """Of a dataset's content, not its bytes: decoded pixels (frames, and the label maps in
    the masks tables) and table values. The bytes change with the packages: a Parquet file
    records its writer's version, and a PNG encoder may compress differently."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        h.update(str(p.relative_to(folder)).encode())
        if p.suffix == ".png":
            h.update(_pixels(p.read_bytes()))
        elif p.suffix == ".parquet":
            table = pq.read_table(p)
            for name, column in zip(table.column_names, table.columns, strict=True):
                h.update(f"{name}: {column.type}".encode())
                if pa.types.is_binary(column.type):
                    for png in column.to_pylist():
                        h.update(_pixels(png))
                else:
                    h.update(repr(column.to_pylist()).encode())
        else:
            h.update(p.read_bytes())
    return h.hexdigest()


def test_default_output_of_a_seed_is_unchanged(tmp_path):
    # Digest of this dataset (frames, ground truth, synth.json, project.yaml) as the code
    # before rest and huddle existed (commit 4606882) made it: opting out must leave it as it
    # was. (Its bytes, made by 4606882 and by 353022c with the packages of 2026-12-25, were
    # equal file by file; the digest is of the content so that new packages keep it.)
    make_dataset(tmp_path, SynthConfig(frames=45, width=96, height=96, frame_format="png", seed=3))
    assert _digest(tmp_path) == "eff983189d7d1e5e5eb9f6eaa07d2705842b17e24052409037b10608b6966232"
    assert "rest" not in json.loads((tmp_path / "synth.json").read_text())["config"]


def _steps(world: World) -> np.ndarray:
    """Per-frame displacement of every agent (pixels), shape (F - 1, N)."""
    return np.linalg.norm(np.diff(world.poses[:, :, :2], axis=0), axis=2)


@pytest.mark.parametrize("parts", [("start",), ("end",), ("start", "middle", "end")])
def test_rest_holds_every_animal_still_for_its_thirds(parts):
    cfg = SynthConfig(frames=300, width=128, height=128, seed=1, rest=parts)
    world, plain = World(cfg, 0), World(SynthConfig(frames=300, width=128, height=128, seed=1), 0)
    third = 100
    held = world.resting
    assert held.sum() >= third * len(parts)
    if "start" in parts:
        assert held[:third].all()
    if "end" in parts:
        assert held[-third:].all()
    if "middle" in parts:
        assert held[third : 2 * third].sum() >= third - 5  # moved back to an ``other`` frame
    # Held frames: identical poses, mode rest, label other.
    for start in np.flatnonzero(np.diff(np.concatenate([[0], held.astype(int)])) == 1):
        stop = start + np.argmin(held[start:]) if not held[start:].all() else len(held)
        assert (world.poses[start:stop] == world.poses[start]).all()
    assert (world.modes[held] == M["rest"]).all()
    assert (world.labels[held] == OTHER).all()
    # The motion is delayed, not cut: no jump where a rest ends, the same path as without.
    assert _steps(world).max() <= _steps(plain).max() + 1e-6
    moving = np.flatnonzero(~held)
    if len(moving):
        first = moving[0]
        assert np.allclose(world.poses[first], plain.poses[first - held[:first].sum()])
    # The schedule still covers the video and matches the labels.
    assert world.schedule[0].start == 0 and world.schedule[-1].stop == 300
    for b in world.schedule:
        assert (world.labels[b.start : b.stop] == b.label).all()
    # A resting animal shows in the rendered frames as the same pixels (up to sensor noise).
    if "start" in parts:
        a, b = world.render(0), world.render(third - 1)
        assert (a.label_map == b.label_map).all()


def test_a_huddle_presses_same_look_animals_together_for_seconds():
    cfg = SynthConfig(frames=600, width=192, height=192, seed=2, huddle_s=10.0)
    world = World(cfg, 0)
    start, stop = world.huddle
    assert stop - start == 300 and start == 150
    assert (world.modes[start:stop] == M["huddle"]).all()
    assert (world.labels[start:stop] == OTHER).all()
    kernel = np.ones((3, 3), np.uint8)
    settled = range(start + 90, stop, 10)  # 3 s to walk there, then in contact
    touching = []
    for t in settled:
        g = world.render(t).label_map
        touching.append(bool((cv2.dilate((g == 1).astype(np.uint8), kernel) & (g == 2)).any()))
    assert np.mean(touching) >= 0.9, touching
    # nearly still once settled (a fraction of a body length per second)
    centre = world.poses[start + 90 : stop, :, :2].mean(axis=1)
    assert np.linalg.norm(centre[-1] - centre[0]) < 0.5 * world.body.length


def test_rest_and_huddle_errors_name_the_field():
    with pytest.raises(SynthConfigError, match=r"SynthConfig\.rest: must be one of"):
        SynthConfig(rest=("dawn",))
    with pytest.raises(SynthConfigError, match=r"SynthConfig\.rest: expected a list"):
        SynthConfig(rest="start")
    with pytest.raises(SynthConfigError, match=r"SynthConfig\.rest: a part is named twice"):
        SynthConfig(rest=("end", "end"))
    with pytest.raises(SynthConfigError, match=r"SynthConfig\.huddle_s: must be in 0\.\.30"):
        SynthConfig(huddle_s=31.0)
    with pytest.raises(SynthConfigError, match=r"huddle_s: a huddle needs at least 2 agents"):
        SynthConfig(agents=1, huddle_s=2.0)


def test_cli_rest_and_huddle(tmp_path):
    from bkind.cli import main

    out = tmp_path / "cli"
    rc = main(["-q", "synth", str(out), "--frames", "60", "--size", "96x96", "--format", "png",
               "--rest", "start,end", "--huddle", "0.5"])  # fmt: skip
    assert rc == 0
    config = json.loads((out / "synth.json").read_text())["config"]
    assert config["rest"] == ["start", "end"] and config["huddle_s"] == 0.5
    assert main(["-q", "synth", str(tmp_path / "bad"), "--rest", "noon"]) == 2
