import os
import subprocess
import sys
from pathlib import Path

from bkind.cli import build_parser, main

REPO = Path(__file__).resolve().parents[2]


def test_help_lists_commands_without_heavy_imports():
    code = "import sys; from bkind.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    names = build_parser()._subparsers._group_actions[0].choices
    assert {"run", "status"} <= set(names)


def test_bad_project_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "p.yaml"
    bad.write_text("workdir: w\nagents: 2\nvideos: []\n")
    assert main(["run", str(bad)]) == 1
    err = capsys.readouterr().err
    assert f"{bad}: videos: expected a non-empty list" in err
    assert "Traceback" not in err


def test_log_options_are_accepted_after_the_command_too(toy_project, capsys):
    args = build_parser().parse_args(["-v", "status", str(toy_project), "-v", "-q"])
    assert (args.verbose + args.verbose_after, args.quiet or args.quiet_after) == (2, True)
    assert main(["status", str(toy_project), "-q"]) == 0
    assert main(["run", str(toy_project), "--dry-run", "-vv"]) == 0
    assert "would run segment" in capsys.readouterr().out


def test_status_into_a_closed_pipe_ends_quietly(toy_project):
    """``bkind status P.yaml | head -1``: the reader goes away before bkind writes."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "bkind", "status", str(toy_project)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # nobody reads: every write fails with EPIPE
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_every_command_reports_errors_in_one_format(tmp_path, capsys):
    missing = tmp_path / "nowhere.slp"
    argv = ["import", "sleap", str(missing), "--video", str(tmp_path), "--out", str(tmp_path / "p")]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err == f"bkind: error: {missing}: SLEAP file does not exist\n"
    assert main(["import", "sleap", str(missing), "--out", str(tmp_path / "p")]) == 2
    assert capsys.readouterr().err == "bkind: error: bkind import sleap: --video is required\n"
    assert main(["export", str(tmp_path / "none.yaml"), "--format", "dlc-csv", "--out", "x"]) == 1
    assert capsys.readouterr().err.startswith("bkind: error: ")


def test_a_bug_shows_its_traceback_and_exit_code_70(toy_project, capsys, monkeypatch):
    """A ValueError from deep inside is a bug, not bad input: it is not shown as one."""
    from bkind.project import Runner
    from pipeline.errors import EXIT_BUG, BkindError

    def broken(self):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(Runner, "status_table", broken)
    assert main(["status", str(toy_project)]) == EXIT_BUG == 70
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in broken" in err
    assert (
        err.rstrip()
        .splitlines()[-1]
        .startswith(
            "bkind: internal error: ValueError: an internal invariant broke (a bug in bkind-multi"
        )
    )

    def user_error(self):
        raise BkindError(f"{toy_project}: something the user can fix")

    monkeypatch.setattr(Runner, "status_table", user_error)
    assert main(["status", str(toy_project)]) == 1
    assert capsys.readouterr().err == f"bkind: error: {toy_project}: something the user can fix\n"


def test_bad_labels_and_ground_truth_are_the_tools_own_errors(tmp_path, capsys):
    """What a user can fix in an input file is a BkindError: one line on the command line."""
    import numpy as np
    import pandas as pd
    import pytest

    from evaluation.regression import keypoint_matrix
    from pipeline.config import VideoSpec
    from pipeline.errors import BkindError
    from pipeline.labels import labels_to_targets, read_labels

    labels = tmp_path / "labels.parquet"
    pd.DataFrame({"video_id": ["a"], "frame": [0], "behaviour": ["walk"]}).to_parquet(labels)
    with pytest.raises(
        BkindError, match=r"labels\.parquet: labels lack column\(s\) \['behavior'\]"
    ):
        read_labels(VideoSpec("a", tmp_path, "train", labels=labels))
    rows = pd.DataFrame({"frame": [0], "behavior": ["fly"]})
    with pytest.raises(BkindError, match=r"lab: behaviours not in the vocabulary: \['fly'\]"):
        labels_to_targets(rows, np.arange(2), ["walk", "other"], source="lab")
    gt = pd.DataFrame({"frame": [0], "agent": [1], "keypoint": ["nose"], "x": [1.0]})
    with pytest.raises(BkindError, match=r"gt\.parquet: missing columns \['y'\]"):
        keypoint_matrix(gt, np.arange(1), (10, 10), source="gt.parquet")


def test_a_missing_gpu_and_bad_torchrun_variables_are_user_errors(toy_project, monkeypatch):
    import pytest
    import torch

    from bkind.project import load_project
    from pipeline.distributed import dist_info
    from pipeline.errors import BkindError
    from pipeline.stage import StageContext
    from tests.pipeline.toy_stages import COUNT

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    project = load_project(toy_project, stages=[COUNT])
    project = type(project)(**{**project.__dict__, "device": "cuda"})
    ctx = StageContext(project, COUNT, None, {"count": COUNT}, None, list(project.videos))
    with pytest.raises(BkindError, match="device: cuda, but no GPU is visible"):
        ctx.device  # noqa: B018
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(BkindError, match="RANK/LOCAL_RANK/WORLD_SIZE are not integers"):
        dist_info()


def test_bkind_makes_arrow_use_the_system_allocator(tmp_path):
    """Set before pyarrow is imported (mimalloc, its default, kept what stages freed)."""
    code = (
        "from bkind.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "import pyarrow\nprint(pyarrow.default_memory_pool().backend_name)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "ARROW_DEFAULT_MEMORY_POOL"}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "system"
