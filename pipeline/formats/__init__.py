"""The ecosystem's pose and behaviour formats, and the registry of those ``bkind import`` reads.

One module per external format (:mod:`~pipeline.formats.calms21`,
:mod:`~pipeline.formats.flyvsfly`, :mod:`~pipeline.formats.sleap`,
:mod:`~pipeline.formats.dlc`, :mod:`~pipeline.formats.overlay_video`). They meet in two
modules: :mod:`~pipeline.formats.pose` (the :class:`~pipeline.formats.pose.Pose` every reader
returns and every writer takes) and :mod:`~pipeline.formats.importing` (the project layout
every import writes).

:data:`IMPORTS` holds one :class:`ImportFormat` per importable format: its name, what its
source is, its synopsis and options on the command line, and the ``module:function`` that runs
it. ``bkind import`` (:mod:`bkind.commands.import_`) builds its parser from these entries and
imports a format's module only to run it, so this module imports nothing heavy and
``bkind --help`` stays fast. Adding an import format is its module (with a
``run_import(args) -> Path``) and one entry here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse


@dataclass(frozen=True)
class ImportOption:
    """One option of ``bkind import`` as one format takes it.

    Formats may share an option (the same ``flag``): each gives its own ``help``, and
    ``bkind import --help`` shows them side by side (``sleap/dlc: ...; flyvsfly: ...``); the
    argparse settings (``dest``, ``metavar``, ``type``, ``choices``, ``action``) must agree.

    Attributes
    ----------
    flag
        The option, e.g. ``--video``.
    help
        What it means for this format.
    required
        The format needs it (checked by ``bkind import``, which names the format).
    """

    flag: str
    help: str
    dest: str | None = None
    metavar: str | None = None
    type: Callable[[str], Any] | None = None
    choices: tuple[str, ...] | None = None
    action: str | None = None
    required: bool = False

    def argparse_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``add_argument`` besides ``help``."""
        kwargs = {
            "dest": self.dest,
            "metavar": self.metavar,
            "type": self.type,
            "choices": None if self.choices is None else list(self.choices),
            "action": self.action,
        }
        return {k: v for k, v in kwargs.items() if v is not None}

    @property
    def key(self) -> str:
        """The attribute of the parsed arguments that holds the option's value."""
        return self.dest or self.flag.lstrip("-").replace("-", "_")


@dataclass(frozen=True)
class ImportFormat:
    """One format of ``bkind import``.

    Attributes
    ----------
    name
        The ``FORMAT`` argument, e.g. ``sleap``.
    title
        The format's name in prose, e.g. ``SLEAP``.
    source
        What ``SRC`` is for this format.
    usage
        The synopsis after ``bkind import NAME``; a newline continues it on an indented line.
    options
        The options the format takes besides ``--out`` (others are an error).
    run
        ``module:function``; the function takes the parsed arguments and returns the
        written ``project.yaml``.
    """

    name: str
    title: str
    source: str
    usage: str
    options: tuple[ImportOption, ...]
    run: str

    def function(self) -> Callable[[argparse.Namespace], Path]:
        """Import and return the function that runs this import."""
        module, _, attr = self.run.partition(":")
        return getattr(importlib.import_module(module), attr)


# pipeline.config.SPLITS, spelled out: that module imports numpy, which this one must not.
_SPLITS = ("train", "test")

SKIP_MISSING_VIDEOS = ImportOption(
    "--skip-missing-videos",
    "leave out sequences without a video instead of failing",
    action="store_true",
)
"""The option of the dataset imports (many sequences, each with its video)."""

POSE_OPTIONS = (
    ImportOption("--video", "the video (or frame folder) of the file", metavar="V", required=True),
    ImportOption("--id", "video id (default: video file stem)", dest="video_id", metavar="ID"),
    ImportOption("--split", "split of the video (default train)", choices=_SPLITS),
    ImportOption(
        "--test-fraction",
        "cut the video into <id>_train (the first frames) and <id>_test (the last F of them, "
        "e.g. 0.2), frame ranges of the same file, so the keypoint regression can be scored",
        type=float,
        metavar="F",
    ),
)
"""The options of the one-video pose imports (:func:`pipeline.formats.importing.import_pose`)."""

IMPORTS: tuple[ImportFormat, ...] = (
    ImportFormat(
        "calms21",
        "CalMS21",
        source="folder with calms21_task1_{train,test}.json",
        usage="ROOT --out DIR [--videos DIR] [--skip-missing-videos]",
        options=(
            ImportOption(
                "--videos", "folder in which task1_videos_mp4/ lies (default: SRC)", metavar="DIR"
            ),
            SKIP_MISSING_VIDEOS,
        ),
        run="pipeline.formats.calms21:run_import",
    ),
    ImportFormat(
        "flyvsfly",
        "Fly vs. Fly",
        source="folder tree with *_track.mat/*_actions.mat",
        usage="ROOT --out DIR [--split train|test] [--skip-missing-videos]",
        options=(
            ImportOption(
                "--split", "split of movies whose path has no train/test folder", choices=_SPLITS
            ),
            SKIP_MISSING_VIDEOS,
        ),
        run="pipeline.formats.flyvsfly:run_import",
    ),
    ImportFormat(
        "sleap",
        "SLEAP",
        source=".slp or analysis .h5",
        usage="FILE.slp|FILE.analysis.h5 --video V --out DIR [--id ID] [--split S]\n"
        "[--test-fraction F] [--agents N]",
        options=(
            *POSE_OPTIONS,
            ImportOption("--agents", "number of tracks to keep", type=int, metavar="N"),
        ),
        run="pipeline.formats.sleap:run_import",
    ),
    ImportFormat(
        "dlc",
        "DeepLabCut",
        source=".h5 or .csv",
        usage="FILE.h5|FILE.csv --video V --out DIR [--id ID] [--split S] [--test-fraction F]",
        options=POSE_OPTIONS,
        run="pipeline.formats.dlc:run_import",
    ),
)
"""The formats of ``bkind import``, in the order its help lists them."""

FORMATS = tuple(f.name for f in IMPORTS)
"""The source formats ``bkind import`` understands."""
