"""Where the benchmarks find the shared real videos (never needed by the tests).

``$BKIND_SHARED_DATA`` names the data folder (the one that holds ``flies/``); without it, the
folder is ``../shared/data`` beside the repository, where a checkout of the project has it.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = "BKIND_SHARED_DATA"


def shared_data() -> Path:
    """The shared data folder: ``$BKIND_SHARED_DATA``, else ``../shared/data`` of the repo."""
    value = os.environ.get(ENV)
    return Path(value).expanduser().resolve() if value else REPO.parent / "shared" / "data"


def flies() -> Path:
    """The folder of the two SLEAP fly videos and their keypoints."""
    return shared_data() / "flies"
