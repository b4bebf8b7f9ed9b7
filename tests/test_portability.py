"""The repository runs from any folder on any machine: no tracked file names a machine's paths."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# An absolute path into a home or work folder of some machine (the build machine's checkout
# and shared data lived under a top-level "work" folder); /tmp examples in commands are fine.
MACHINE_PATH = re.compile(r"(?<![\w.~])/(?:work|root|home|Users)/[\w.-]+")


def tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout
    return [REPO / name for name in out.decode().split("\0") if name]


def test_the_pattern_finds_a_machine_path():
    # Built from parts, so that this file does not itself hold such a path.
    assert MACHINE_PATH.search("data: /" + "work/shared/data/flies/fly.mp4")
    assert MACHINE_PATH.search("see /" + "home/alice/videos")
    assert not MACHINE_PATH.search("--workdir /tmp/demo-full and ../shared/data/flies")


def test_no_tracked_file_names_an_absolute_path_of_a_machine():
    hits = []
    for path in tracked_files():
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, FileNotFoundError):
            continue  # binary files (PNG, Parquet) and files deleted in the working tree
        for n, line in enumerate(text.splitlines(), 1):
            if m := MACHINE_PATH.search(line):
                hits.append(f"{path.relative_to(REPO)}:{n}: {m.group(0)}")
    assert not hits, "absolute paths of a machine in tracked files:\n" + "\n".join(hits)
