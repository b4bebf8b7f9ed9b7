"""The product's stages handed to the framework: a project loader and a runner that know them.

:func:`pipeline.config.load_project` and :class:`pipeline.runner.Runner` take the list of
stages they serve; the command line, the benchmarks and the tests use these two, which pass
:data:`stages.STAGES` unless told otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pipeline import config, runner
from pipeline.stage import Stage
from stages import STAGES


def load_project(path: str | Path, stages: Sequence[Stage] | None = None) -> config.Project:
    """Load and validate a project file against the product's stages (or the ones given).

    See :func:`pipeline.config.load_project` for what is checked.
    """
    return config.load_project(path, STAGES if stages is None else stages)


class Runner(runner.Runner):
    """:class:`pipeline.runner.Runner` whose stages default to the product's (:data:`stages.STAGES`)."""

    def __init__(
        self,
        project: config.Project,
        stages: Sequence[Stage] | None = None,
        check_inputs: bool = True,
        verify: bool = False,
    ):
        super().__init__(
            project, STAGES if stages is None else stages, check_inputs=check_inputs, verify=verify
        )
