"""Shared test fixtures: small projects written on the fly."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml


def write_project(root: Path, videos: dict[str, str] | None = None, **extra) -> Path:
    """Write a project whose 'videos' are text files of numbers (for the toy stages)."""
    videos = videos or {"a": "1\n2\n3\n", "b": "4\n5\n", "c": "6\n"}
    entries = []
    for i, (vid, text) in enumerate(videos.items()):
        p = root / "videos" / f"{vid}.txt"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        entries.append(
            {"id": vid, "path": f"videos/{vid}.txt", "split": "train" if i % 2 == 0 else "test"}
        )
    data = {"workdir": "work", "agents": 2, "videos": entries, **extra}
    path = root / "project.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture
def toy_project(tmp_path):
    return write_project(tmp_path)
