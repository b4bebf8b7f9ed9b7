from dataclasses import dataclass
from typing import Literal

import pytest
import yaml

from bkind.project import load_project
from pipeline.config import ProjectError, config_from_dict
from pipeline.video import Clip
from tests.conftest import write_project
from tests.pipeline.toy_stages import TOY_STAGES


def load(path):
    return load_project(path, stages=TOY_STAGES)


def edit(path, fn):
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data))
    return path


def test_valid_project_resolves_paths(toy_project):
    p = load(toy_project)
    assert p.agents == 2
    assert [v.id for v in p.videos] == ["a", "b", "c"]
    assert p.workdir == (toy_project.parent / "work").resolve()
    assert p.videos[0].path.is_absolute() and p.videos[0].path.exists()
    assert [v.id for v in p.split("test")] == ["b"]
    assert p.videos[0].frames is None and p.videos[0].source == p.videos[0].path


def test_frame_range_makes_a_clip(toy_project):
    edit(toy_project, lambda d: d["videos"][0].update(frames=[100, None]))
    edit(toy_project, lambda d: d["videos"][1].update(frames=[0, 2400]))
    a, b, _ = load(toy_project).videos
    assert a.frames == (100, None) and a.source == Clip(a.path, 100, None)
    assert b.source == Clip(b.path, 0, 2400)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(extra=1), "unknown key 'extra'"),
        (lambda d: d.update(agents=-1), "agents: must be a positive integer"),
        (lambda d: d.update(agents="two"), "agents: must be a positive integer"),
        (
            lambda d: d["videos"][1].update(split="val"),
            "videos[1] (id 'b').split: must be 'train' or 'test'",
        ),
        (lambda d: d["videos"][1].update(id="a"), "duplicate video id 'a'"),
        (lambda d: d["videos"][0].update(id="../x"), "not a safe video id"),
        (lambda d: d["videos"][0].update(id="a/b"), "not a safe video id"),
        (lambda d: d["videos"][0].update(id=".hidden"), "not a safe video id"),
        (
            lambda d: d["videos"][2].update(path="videos/nope.mp4"),
            "videos[2] (id 'c').path: video file",
        ),
        (lambda d: d["videos"][0].update(labels="nope.parquet"), "videos[0] (id 'a').labels: file"),
        (lambda d: d["videos"][0].update(fsp=30), "unknown key 'fsp' (did you mean 'fps'?)"),
        (lambda d: d["videos"][0].pop("split"), "missing required key 'split'"),
        (
            lambda d: d.update(stages={"count": {"scale": "big"}}),
            "stages.count.scale: expected a number",
        ),
        (lambda d: d.update(stages={"count": {"scael": 2}}), "stages.count: unknown key 'scael'"),
        (lambda d: d.update(stages={"nosuch": {}}), "stages: unknown key 'nosuch'"),
        (lambda d: d.update(device="tpu"), "device: must be one of"),
        (lambda d: d.update(videos=[]), "videos: expected a non-empty list"),
        (lambda d: d["videos"][0].update(frames=[5]), "videos[0] (id 'a').frames: expected"),
        (lambda d: d["videos"][0].update(frames=[-1, 4]), "frames: expected [start, stop]"),
        (lambda d: d["videos"][0].update(frames=[1.5, 4]), "frames: expected [start, stop]"),
        (lambda d: d["videos"][0].update(frames=[9, 4]), "stop (4) must be greater"),
    ],
)
def test_bad_projects_name_file_and_key(toy_project, mutate, message):
    edit(toy_project, mutate)
    with pytest.raises(ProjectError) as exc:
        load(toy_project)
    assert message in str(exc.value)
    assert str(toy_project) in str(exc.value)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(ProjectError, match="does not exist"):
        load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("workdir: [unclosed\n")
    with pytest.raises(ProjectError, match="not valid YAML"):
        load(bad)
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ProjectError, match="mapping at the top level"):
        load(bad)


def test_yaml_is_safe_loaded(tmp_path):
    path = write_project(tmp_path)
    path.write_text(path.read_text() + "\nevil: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(ProjectError, match="not valid YAML"):
        load(path)


@dataclass(frozen=True)
class Cfg:
    k: int = 3
    mode: Literal["a", "b"] = "a"
    sizes: tuple[int, ...] = (1, 2)
    path: str | None = None
    rate: float = 0.5
    budget: int | Literal["auto"] = "auto"

    def validate(self):
        if self.k < 1:
            raise ValueError("k: must be >= 1")


def test_config_from_dict_types_and_ranges():
    c = config_from_dict(Cfg, {"k": 5, "mode": "b", "sizes": [4, 5], "rate": 1}, "f.yaml: s")
    assert c == Cfg(k=5, mode="b", sizes=(4, 5), rate=1.0)
    assert config_from_dict(Cfg, {"budget": 300}, "x").budget == 300
    assert config_from_dict(Cfg, {"budget": "auto"}, "x").budget == "auto"
    assert config_from_dict(Cfg, None, "x") == Cfg()
    for data, msg in [
        ({"k": True}, "f.yaml: s.k: expected an integer"),
        ({"mode": "c"}, "s.mode: must be one of 'a', 'b'"),
        ({"sizes": [1, "x"]}, "s.sizes[1]: expected an integer"),
        ({"path": 3}, "s.path: expected str or null"),
        ({"budget": "many"}, "s.budget: expected int or 'auto', got 'many'"),
        ({"budget": 2.5}, "s.budget: expected int or 'auto', got 2.5"),
        ({"budget": True}, "s.budget: expected int or 'auto', got True"),
        ({"k": 0}, "f.yaml: s: k: must be >= 1"),
    ]:
        with pytest.raises(ProjectError) as exc:
            config_from_dict(Cfg, data, "f.yaml: s")
        assert msg in str(exc.value)
