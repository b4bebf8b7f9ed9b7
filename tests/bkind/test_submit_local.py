"""The SLURM array script of ``bkind submit``, its tasks run locally, against a plain ``bkind run``.

No SLURM here: each array task is ``SLURM_ARRAY_TASK_ID=i bash script``, all started at once
(as a cluster would) on the real ``segment`` stage of a small synthetic project.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pandas as pd
import pytest
import yaml

from bkind.commands.submit import render_script
from bkind.project import Runner, load_project

N_VIDEOS, SHARDS = 3, 3


@pytest.fixture(scope="module")
def two_projects(tmp_path_factory):
    """The same synthetic videos in two projects with different work directories."""
    from evaluation.synth import SynthConfig, make_dataset

    root = tmp_path_factory.mktemp("submit")
    path = make_dataset(root, SynthConfig(frames=40, videos=N_VIDEOS, width=64, height=64, seed=11))
    data = yaml.safe_load(path.read_text())
    data["device"] = "cpu"
    paths = {}
    for name in ("array", "plain"):
        p = root / f"{name}.yaml"
        p.write_text(yaml.safe_dump({**data, "workdir": f"work_{name}"}, sort_keys=False))
        paths[name] = p
    return paths


def _tables(workdir, video_id):
    seg = workdir / "segment"
    return {
        kind: pd.read_parquet(seg / f"{video_id}.{kind}.parquet") for kind in ("masks", "tracks")
    }


def test_array_tasks_run_locally_equal_a_plain_run(two_projects, tmp_path):
    array = load_project(two_projects["array"])
    script = tmp_path / "segment.sbatch"
    script.write_text(render_script(array.path, array.workdir, "segment", SHARDS))
    assert (
        f'-m bkind run {array.path} --stage segment --shard "${{SLURM_ARRAY_TASK_ID}}/{SHARDS}"'
        in (script.read_text())
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            ["bash", str(script)],
            env={**env, "SLURM_ARRAY_TASK_ID": str(i)},
            cwd=tmp_path,  # the script must not depend on where it starts
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(SHARDS)
    ]
    outs = [p.communicate(timeout=180)[0] for p in procs]
    assert [p.returncode for p in procs] == [0] * SHARDS, "\n---\n".join(outs)

    # Without a task id the script refuses to run (it is meant for sbatch).
    res = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env)
    assert res.returncode != 0 and "SLURM_ARRAY_TASK_ID" in res.stderr

    plain = load_project(two_projects["plain"])
    manifests = Runner(plain).run(stage="segment")
    assert sorted(m["video"] for m in manifests) == sorted(v.id for v in plain.videos)

    runner = Runner(array)
    for video in array.videos:
        got, want = _tables(array.workdir, video.id), _tables(plain.workdir, video.id)
        for kind in ("masks", "tracks"):
            assert len(got[kind]) > 0
            pd.testing.assert_frame_equal(got[kind], want[kind], check_exact=True)
        # The manifests record the same content hashes for the same artifacts.
        seg = runner.stages["segment"]
        ours = runner.manifest_path(seg, video.id).read_text()
        theirs = Runner(plain).manifest_path(seg, video.id).read_text()
        hashes = [{o["path"]: o["hash"] for o in json.loads(m)["outputs"]} for m in (ours, theirs)]
        assert hashes[0] == hashes[1] and len(hashes[0]) >= 2

    res = subprocess.run(
        [sys.executable, "-m", "bkind", "status", str(array.path)],
        capture_output=True,
        text=True,
        check=True,
    )
    segment_lines = [line.split() for line in res.stdout.splitlines() if line.startswith("segment")]
    assert sorted(line[1] for line in segment_lines) == sorted(v.id for v in array.videos)
    assert all(line[2] == "fresh" for line in segment_lines), res.stdout
    # Nothing of the segment stage is left to run: the array tasks did all of it.
    assert runner.plan(until="segment") == []
