import subprocess
import sys

from pipeline.cli import build_parser, main


def test_help_lists_commands_without_heavy_imports():
    code = "import sys; from pipeline.cli import build_parser; build_parser(); print('torch' in sys.modules)"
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
