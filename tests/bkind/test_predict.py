"""``bkind predict``: a new video into a trained project, predicted without training.

The command runs on the toy stages of tests/stages/test_evaluate.py (stand-in segment,
discover, heatmaps and features; the real classify, predict and evaluate), put in place of
the product's stages.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
import yaml

from bkind.cli import main
from tests.stages import test_evaluate as te
from tests.stages.test_predict import manifests, trained_project


@pytest.fixture
def toy_stages(monkeypatch):
    monkeypatch.setattr("bkind.project.STAGES", te.STAGES)
    torch.set_num_threads(1)


def comment(path: Path) -> str:
    """Add comments to the project file (a hand-written one has them); its new text."""
    text = path.read_text().replace("videos:\n", "# my project\nvideos:  # the recordings\n", 1)
    path.write_text(text)
    return text


def test_predict_adds_the_video_runs_it_alone_and_says_where_the_results_are(
    tmp_path, toy_stages, capsys
):
    path = trained_project(tmp_path)
    before_text = comment(path)
    work = tmp_path / "work"
    before = manifests(work)
    assert main(["predict", str(path), "--video", str(tmp_path / "videos" / "v3")]) == 0
    out = capsys.readouterr().out

    doc = yaml.safe_load(path.read_text())
    assert doc["videos"][-1] == {"id": "v3", "path": "videos/v3", "split": "test"}
    assert path.read_text().startswith(before_text.split("stages:")[0])  # comments kept
    assert manifests(work) == before  # nothing trained
    ran = {p.parent.name for p in work.glob("*/v3.manifest.json")}
    assert ran == {"segment", "heatmaps", "features", "predict"}
    assert (work / "evaluate" / "v3.ethogram.png").is_file()
    bouts = pd.read_parquet(work / "evaluate" / "bouts.parquet")
    n = int((bouts.video_id == "v3").sum())
    assert f"predictions  {work / 'predict' / 'v3.parquet'}" in out
    assert f"bouts        {work / 'evaluate' / 'bouts.csv'} ({n} bouts: " in out
    assert f"ethogram     {work / 'evaluate' / 'v3.ethogram.png'}" in out

    # The same video again: reused, nothing to run.
    evaluated = (work / "evaluate" / "manifest.json").read_bytes()
    assert main(["predict", str(path), "--video", str(tmp_path / "videos" / "v3")]) == 0
    assert len(yaml.safe_load(path.read_text())["videos"]) == 4
    assert (work / "evaluate" / "manifest.json").read_bytes() == evaluated


def test_predict_on_a_stale_classifier_stops_before_anything_runs(tmp_path, toy_stages, capsys):
    path = trained_project(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["stages"]["classify"]["epochs"] = 3
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    text = path.read_text()
    code = main(["predict", str(path), "--video", str(tmp_path / "videos" / "v3")])
    err = capsys.readouterr().err
    assert code == 1
    assert err.strip() == (
        f"bkind: error: {path}: classify is stale (params changed): bkind predict applies the "
        f"trained models and never trains; run `bkind run {path}` first"
    )
    assert path.read_text() == text  # the project file is unchanged
    assert not list((tmp_path / "work").glob("*/v3.*"))  # nothing ran for the new video
    assert not list(tmp_path.glob(".project.yaml.*"))  # no temporary left


def test_predict_on_an_untrained_project_names_the_model_to_train(tmp_path, toy_stages, capsys):
    path = trained_project(tmp_path, run=False)
    code = main(["predict", str(path), "--video", str(tmp_path / "videos" / "v3")])
    assert code == 1
    err = capsys.readouterr().err
    assert "discover is missing: bkind predict applies the trained models and never trains" in err
    assert not (tmp_path / "work" / "segment").exists()


def test_predict_refuses_an_id_of_another_video(tmp_path, toy_stages, capsys):
    path = trained_project(tmp_path)
    text = path.read_text()
    video = str(tmp_path / "videos" / "v3")
    assert main(["predict", str(path), "--video", video, "--id", "v0"]) == 1
    err = capsys.readouterr().err
    assert f"video id 'v0' is already in the project for {tmp_path / 'videos' / 'v0'}" in err
    assert "--id" in err
    assert main(["predict", str(path), "--video", str(tmp_path / "videos" / "v0"), "--id", "x"])
    err = capsys.readouterr().err
    assert "is already in the project as video 'v0', not 'x'" in err
    assert path.read_text() == text


def test_predict_writes_the_project_file_from_its_data_when_the_text_cannot_take_the_entry(
    tmp_path, caplog
):
    from pipeline.project_file import add_video

    path = tmp_path / "project.yaml"
    path.write_text("workdir: w  # comment\nvideos: [{id: a, path: a, split: train}]\n")
    entry = {"id": "b", "path": "b", "split": "test"}
    add_video(path, entry)
    assert yaml.safe_load(path.read_text())["videos"][-1] == entry
    assert "its comments are lost" in caplog.text

    def refuse(candidate: Path) -> None:
        assert yaml.safe_load(candidate.read_text())["videos"][-1]["id"] == "c"
        raise RuntimeError("no")

    text = path.read_text()
    with pytest.raises(RuntimeError):
        add_video(path, {**entry, "id": "c"}, check=refuse)
    assert path.read_text() == text and sorted(p.name for p in tmp_path.iterdir()) == [
        "project.yaml"
    ]
