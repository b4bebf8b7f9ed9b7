import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from bkind.project import Runner, load_project
from pipeline.runner import RunError, parse_shard, shard_videos
from pipeline.store import read_table
from tests.conftest import write_project
from tests.pipeline.toy_stages import SLOW, TOY_STAGES

REPO = Path(__file__).resolve().parents[2]


def runner(path, stages=TOY_STAGES):
    return Runner(load_project(path, stages=stages), stages=stages)


def states(r):
    return {(s.stage, s.video): s.state for s in r.status_table()}


def ran(manifests):
    return sorted((m["stage"], m["video"]) for m in manifests)


def set_stage(path, name, **params):
    data = yaml.safe_load(path.read_text())
    data.setdefault("stages", {})[name] = params
    path.write_text(yaml.safe_dump(data))


def test_first_run_writes_everything_second_run_nothing(toy_project):
    r = runner(toy_project)
    assert set(states(r).values()) == {"missing"}
    first = r.run()
    assert len(first) == 3 + 1 + 3
    work = toy_project.parent / "work"
    for vid in "abc":
        assert (work / "count" / f"{vid}.parquet").is_file()
        assert (work / "count" / f"{vid}.manifest.json").is_file()
    assert (work / "total" / "manifest.json").is_file()
    totals = read_table(work / "total" / "totals.parquet").to_pydict()
    assert totals == {"video_id": ["a", "b", "c"], "total": [6.0, 9.0, 6.0]}
    assert set(states(runner(toy_project)).values()) == {"fresh"}
    assert runner(toy_project).run() == []


def test_param_change_makes_stage_and_downstream_stale_not_upstream(toy_project):
    runner(toy_project).run()
    set_stage(toy_project, "count", scale=2.0)
    st = states(runner(toy_project))
    assert all(st[("count", v)] == "stale" for v in "abc")
    assert st[("total", None)] == "stale" and st[("double", "a")] == "stale"
    reasons = {s.stage: s.reasons for s in runner(toy_project).status_table()}
    assert reasons["count"] == ["params changed"]
    set_stage(toy_project, "count", scale=1.0)
    set_stage(toy_project, "double", factor=3)
    st = states(runner(toy_project))
    assert st[("count", "a")] == "fresh" and st[("total", None)] == "fresh"
    assert st[("double", "a")] == "stale"
    assert ran(runner(toy_project).run()) == [("double", "a"), ("double", "b"), ("double", "c")]


def test_changed_input_and_changed_upstream_artifact(toy_project):
    runner(toy_project).run()
    (toy_project.parent / "videos" / "b.txt").write_text("7\n8\n")
    st = states(runner(toy_project))
    assert st[("count", "b")] == "stale" and st[("count", "a")] == "fresh"
    assert ran(runner(toy_project).run()) == [("count", "b"), ("double", "b"), ("total", None)]
    # someone edits an upstream artifact by hand: it and everything below it is stale
    art = toy_project.parent / "work" / "count" / "a.parquet"
    t = read_table(art)
    import pyarrow.parquet as pq

    pq.write_table(t.slice(0, 1), art)
    r = runner(toy_project)
    st = states(r)
    assert st[("count", "a")] == "stale" and st[("double", "a")] == "stale"
    assert st[("total", None)] == "stale" and st[("double", "b")] == "fresh"
    assert any("modified" in x for s in r.status_table() if s.stage == "count" for x in s.reasons)


def test_frame_range_and_fps_of_a_video_are_inputs(toy_project):
    runner(toy_project).run()
    data = yaml.safe_load(toy_project.read_text())
    data["videos"][0]["frames"] = [0, 2]
    data["videos"][1]["fps"] = 25.0
    toy_project.write_text(yaml.safe_dump(data))
    r = runner(toy_project)
    st = states(r)
    assert st[("count", "a")] == "stale" and st[("count", "b")] == "stale"
    assert st[("count", "c")] == "fresh"
    reasons = {(s.stage, s.video): s.reasons for s in r.status_table()}
    assert reasons[("count", "a")] == ["upstream changed: frames:a"]
    assert reasons[("count", "b")] == ["upstream changed: fps:b"]


def test_stage_option_reruns_only_that_stage(toy_project):
    runner(toy_project).run()
    assert ran(runner(toy_project).run(stage="double")) == [
        ("double", "a"),
        ("double", "b"),
        ("double", "c"),
    ]
    assert ran(runner(toy_project).run(stage="total")) == [("total", None)]


def test_stage_option_names_missing_or_stale_upstream(toy_project):
    with pytest.raises(RunError, match="upstream stage count/a is missing"):
        runner(toy_project).run(stage="total")
    runner(toy_project).run()
    set_stage(toy_project, "count", scale=3.0)
    with pytest.raises(RunError, match=r"upstream stage count/a is stale \(params changed\)"):
        runner(toy_project).run(stage="double")


def test_from_until_video_and_dry_run(toy_project):
    r = runner(toy_project)
    assert ran(r.run(until="count")) == [("count", "a"), ("count", "b"), ("count", "c")]
    plan = runner(toy_project).plan()
    assert [(s.name, v) for s, v, _ in plan] == [
        ("total", None),
        ("double", "a"),
        ("double", "b"),
        ("double", "c"),
    ]
    assert (
        runner(toy_project).run(video="b")
        and states(runner(toy_project))[("double", "a")] == "missing"
    )
    runner(toy_project).run()
    plan = runner(toy_project).plan(from_="count")
    assert [(s.name, v, why) for s, v, why in plan][:3] == [("count", v, "forced") for v in "abc"]
    assert {s.name for s, _, _ in plan} == {"count", "total", "double"}
    # forced re-run with identical outputs leaves downstream fresh (hashes equal)
    assert ran(runner(toy_project).run(from_="count")) == [
        ("count", "a"),
        ("count", "b"),
        ("count", "c"),
    ]
    with pytest.raises(RunError, match="unknown stage 'nope'"):
        runner(toy_project).plan(stage="nope")


def test_shards_partition_videos_exactly_once(tmp_path):
    path = write_project(tmp_path, {f"v{i:02d}": f"{i}\n" for i in range(11)})
    project = load_project(path, stages=TOY_STAGES)
    for n in (1, 2, 3, 4, 11, 13):
        seen = [v.id for i in range(n) for v in shard_videos(project.videos, (i, n))]
        assert sorted(seen) == sorted(v.id for v in project.videos)
    for bad in ("3/3", "x/2", "1", "-1/2"):
        with pytest.raises(RunError, match="--shard"):
            parse_shard(bad)
    r = runner(path)
    got = ran(r.run(shard=(1, 4)))
    assert got == [
        ("count", "v01"),
        ("count", "v05"),
        ("count", "v09"),
        ("double", "v01"),
        ("double", "v05"),
        ("double", "v09"),
    ]


def test_failed_stage_keeps_previous_artifact_and_writes_no_manifest(tmp_path):
    path = write_project(tmp_path, {"a": "1\n"})
    stages = [SLOW]
    r = Runner(load_project(path, stages=stages), stages=stages)
    r.run()
    art = tmp_path / "work" / "slow" / "a.parquet"
    set_stage(path, "slow", rows=60, fail_at=30)
    with pytest.raises(RuntimeError, match="failing on purpose"):
        Runner(load_project(path, stages=stages), stages=stages).run()
    assert read_table(art).num_rows == 50
    st = Runner(load_project(path, stages=stages), stages=stages).status_table()
    assert st[0].state == "stale" and "last run failed: RuntimeError" in st[0].label


def test_sigkill_mid_write_leaves_previous_artifact_and_stale_status(tmp_path):
    path = write_project(tmp_path, {"a": "1\n"})
    stages = [SLOW]
    Runner(load_project(path, stages=stages), stages=stages).run()
    art = tmp_path / "work" / "slow" / "a.parquet"
    before = art.read_bytes()
    started = tmp_path / "started"
    set_stage(path, "slow", rows=50, pause=0.2)
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from pipeline.config import load_project; from pipeline.runner import Runner;"
        "from tests.pipeline.toy_stages import SLOW;"
        "Runner(load_project(sys.argv[2], stages=[SLOW]), stages=[SLOW]).run(force=True)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(REPO), str(path)],
        env={**os.environ, "SLOW_STARTED": str(started)},
    )
    deadline = time.time() + 60
    while not started.exists() and time.time() < deadline:
        time.sleep(0.05)
    assert started.exists(), "the stage never started"
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert art.read_bytes() == before
    assert read_table(art).num_rows == 50
    st = Runner(load_project(path, stages=stages), stages=stages).status_table()
    assert st[0].state == "stale"
    assert "interrupted" in st[0].label
    # the next run repairs it
    Runner(load_project(path, stages=stages), stages=stages).run()
    assert (
        Runner(load_project(path, stages=stages), stages=stages).status_table()[0].state == "fresh"
    )


def test_code_change_makes_stage_stale(toy_project, monkeypatch):
    runner(toy_project).run()
    import pipeline.runner as runner_mod

    monkeypatch.setattr(runner_mod, "__version__", "999.0")
    st = runner(toy_project).status_table()
    assert all(s.state == "stale" and "code changed" in s.reasons for s in st)


def test_corrupt_upstream_parquet_reported_with_path(toy_project):
    runner(toy_project).run(until="count")
    art = toy_project.parent / "work" / "count" / "a.parquet"
    art.write_bytes(b"not parquet")
    with pytest.raises(RunError, match="count/a is stale"):
        runner(toy_project).run(stage="total")
    st = {(s.stage, s.video): s for s in runner(toy_project).status_table()}
    assert "output count/a.parquet modified or missing" in st[("count", "a")].label


def test_stage_that_no_setting_needs_is_skipped(toy_project):
    from dataclasses import dataclass

    from pipeline.stage import Artifact, Stage
    from tests.pipeline.toy_stages import COUNT, COUNT_SCHEMA

    @dataclass(frozen=True)
    class UseConfig:
        use_double: bool = True
        factor: int = 1

    double_user = Stage(
        "user",
        ("count", "double"),
        True,
        UseConfig,
        (Artifact("", COUNT_SCHEMA),),
        run="tests.pipeline.toy_stages:double",
        code=("tests.pipeline.toy_stages",),
        needs=lambda c, p: ("count", "double") if c.use_double else ("count",),
    )
    stages = [COUNT, TOY_STAGES[2], double_user]
    set_stage(toy_project, "user", use_double=False)
    r = Runner(load_project(toy_project, stages=stages), stages=stages)
    assert {m["stage"] for m in r.run()} == {"count", "user"}
    set_stage(toy_project, "user", use_double=True)
    r = Runner(load_project(toy_project, stages=stages), stages=stages)
    assert [s.name for s, _, _ in r.plan()].count("double") == 3


def _copy_without_times(src, dst):
    """Copy a folder as scp or ``cp -r`` without ``-p`` does: same bytes, new mtimes."""
    import shutil

    shutil.copytree(src, dst, copy_function=shutil.copyfile)


def test_a_copied_project_folder_stays_fresh(tmp_path):
    src = write_project(tmp_path / "here")
    runner(src).run()
    time.sleep(0.01)  # the copies get other modification times
    _copy_without_times(tmp_path / "here", tmp_path / "scratch" / "there")
    copy = tmp_path / "scratch" / "there" / "project.yaml"
    r = runner(copy)
    assert set(states(r).values()) == {"fresh"}, [s.label for s in r.status_table()]
    assert r.run() == []
    moved = tmp_path / "moved"
    (tmp_path / "here").rename(moved)
    assert set(states(runner(moved / "project.yaml")).values()) == {"fresh"}


def _rewrite_in_place(path, data: bytes):
    """Change bytes without changing the size, then put the old mtime back."""
    st = path.stat()
    assert len(data) == st.st_size
    path.write_bytes(data)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_verify_finds_bytes_changed_in_place_with_the_mtime_restored(toy_project):
    runner(toy_project).run()
    video = toy_project.parent / "videos" / "a.txt"
    _rewrite_in_place(video, video.read_bytes().replace(b"1", b"7"))
    out = toy_project.parent / "work" / "count" / "b.parquet"
    # the file is the same size, so a flipped byte inside it is the in-place change to find
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0xFF
    _rewrite_in_place(out, bytes(data))

    fast = states(runner(toy_project))
    assert fast[("count", "a")] == fast[("count", "b")] == "fresh"  # size and mtime only
    slow = Runner(load_project(toy_project, stages=TOY_STAGES), TOY_STAGES, verify=True)
    labels = {(s.stage, s.video): s.label for s in slow.status_table()}
    assert labels[("count", "a")].startswith("stale (upstream changed: input:videos/a.txt")
    assert labels[("count", "b")] == "stale (output count/b.parquet modified or missing)"
    assert labels[("count", "c")] == "fresh"
    assert states(slow)[("total", None)] == "stale"
    ran_now = ran(slow.run())
    assert ("count", "a") in ran_now and ("count", "b") in ran_now
    assert ("count", "c") not in ran_now
    assert read_table(toy_project.parent / "work" / "count" / "a.parquet").column(
        "value"
    ).to_pylist() == [7.0, 2.0, 3.0]


def test_status_and_run_pass_verify_to_the_runner(toy_project, monkeypatch):
    from bkind.cli import main

    seen = []
    monkeypatch.setattr(Runner, "status_table", lambda self: seen.append(self.verify) or [])
    monkeypatch.setattr(Runner, "plan", lambda self, **kw: seen.append(self.verify) or [])
    assert main(["status", str(toy_project), "--verify"]) == 0
    assert main(["status", str(toy_project)]) == 0
    assert main(["run", str(toy_project), "--dry-run", "--verify"]) == 0
    assert seen == [True, False, True]
