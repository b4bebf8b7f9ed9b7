"""The benchmarks find the shared data beside the repository, or where $BKIND_SHARED_DATA says."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_module():
    spec = importlib.util.spec_from_file_location(
        "shared_data", ROOT / "benchmarks" / "shared_data.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_default_is_shared_data_beside_the_repository(monkeypatch):
    monkeypatch.delenv("BKIND_SHARED_DATA", raising=False)
    assert load_module().flies() == ROOT.parent / "shared" / "data" / "flies"


def test_the_environment_variable_names_another_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("BKIND_SHARED_DATA", str(tmp_path))
    assert load_module().flies() == tmp_path.resolve() / "flies"


def test_fly_configs_name_their_videos_relative_to_themselves():
    import yaml

    for path in sorted((ROOT / "benchmarks" / "configs").glob("*/*.yaml")):
        for video in yaml.safe_load(path.read_text())["videos"]:
            assert not Path(video["path"]).is_absolute(), f"{path}: {video['path']}"
            # ../shared/data beside the repository, as shared_data.flies() resolves it
            resolved = (path.parent / video["path"]).resolve()
            assert resolved.parent == (ROOT.parent / "shared" / "data" / "flies").resolve()
