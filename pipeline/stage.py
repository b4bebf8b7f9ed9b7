"""How a stage is declared, and the context a stage function runs in.

A stage is a declaration (:class:`Stage`: name, upstream stages, config dataclass, artifacts,
the dotted name of its run function) plus that function. Declarations are light: the run
function's module, with its heavy imports, is imported only when the stage actually runs.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from pipeline.config import Project, ProjectError, VideoSpec, stage_config
from pipeline.store import (
    ROW_GROUP_BYTES,
    ROW_GROUP_ROWS,
    ArtifactError,
    TableSpec,
    TableWriter,
    iter_tables,
    read_table,
    write_table,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Artifact:
    """One output of a stage.

    Attributes
    ----------
    name
        ``""`` gives the per-video file ``<video>.parquet``; ``"masks"`` gives
        ``<video>.masks.parquet``; a global Parquet artifact ``"history"`` is ``history.parquet``.
    schema
        Required columns, checked on write and on read; ``None`` for a non-Parquet file.
    per_video
        Whether there is one file per video.
    extra_columns
        dtype every further column must have (``None``: no further columns allowed).
    filename
        File name of a non-Parquet artifact: ``model.pt``, ``report.html`` for a global one;
        for a per-video one a pattern with ``{video}`` (``"{video}.ethogram.png"``).
    optional
        The stage may legitimately not write it (e.g. a report section without ground truth).
    """

    name: str
    schema: pa.Schema | None
    per_video: bool = True
    extra_columns: pa.DataType | None = None
    filename: str | None = None
    optional: bool = False

    @property
    def spec(self) -> TableSpec | None:
        return None if self.schema is None else TableSpec(self.schema, self.extra_columns)

    def file_name(self, video_id: str | None) -> str:
        """The file name of this artifact (for ``video_id`` when per-video)."""
        if self.per_video and video_id is None:
            raise ValueError(f"artifact {self.name!r} is per-video: a video id is needed")
        if self.filename is not None:
            return self.filename.format(video=video_id) if self.per_video else self.filename
        if self.per_video:
            return f"{video_id}.{self.name}.parquet" if self.name else f"{video_id}.parquet"
        return f"{self.name}.parquet"


def _all_videos(project: Project) -> list[VideoSpec]:
    return list(project.videos)


def _no_inputs(project: Project, video: VideoSpec) -> list[Path]:
    return []


@dataclass(frozen=True)
class Stage:
    """Declaration of one pipeline stage (see the module docstring)."""

    name: str
    upstream: tuple[str, ...]
    per_video: bool
    config: type
    artifacts: tuple[Artifact, ...]
    run: str
    code: tuple[str, ...] = ()
    videos: Callable[[Project], list[VideoSpec]] = field(default=_all_videos)
    inputs: Callable[[Project, VideoSpec], list[Path]] = field(default=_no_inputs)
    description: str = ""
    distributed: bool = False  # may run on every rank of a torchrun job
    needs: Callable[[Any, Project], tuple[str, ...]] | None = None

    def upstream_for(self, config: Any, project: Project) -> tuple[str, ...]:
        """The upstream stages this stage reads with ``config`` (a subset of ``upstream``).

        ``needs(config, project)`` lets a setting or the project switch an upstream off:
        features computed from ground-truth keypoints do not need discovered keypoints, and
        a project without behaviour labels has nothing to classify.
        """
        if self.needs is None:
            return self.upstream
        active = tuple(self.needs(config, project))
        extra = set(active) - set(self.upstream)
        if extra:
            raise ValueError(
                f"stage {self.name!r}: needs() names undeclared upstream {sorted(extra)}"
            )
        return active

    def artifact(self, name: str) -> Artifact:
        """The declared artifact called ``name``."""
        for a in self.artifacts:
            if a.name == name:
                return a
        known = ", ".join(repr(a.name) for a in self.artifacts)
        raise ArtifactError(f"stage {self.name!r} declares no artifact {name!r} (has {known})")

    def function(self) -> Callable[[StageContext], Any]:
        """Import and return the stage's run function."""
        module, _, attr = self.run.partition(":")
        return getattr(importlib.import_module(module), attr)


class StageContext:
    """What a running stage sees: its config, its videos, its output folder and its inputs."""

    def __init__(
        self,
        project: Project,
        stage: Stage,
        config: Any,
        stages: dict[str, Stage],
        video: VideoSpec | None,
        videos: list[VideoSpec],
        forced: bool = False,
    ):
        self.project = project
        # ``bkind run --force``: start afresh (e.g. no resume from a training checkpoint).
        self.forced = forced
        self.stage = stage
        self.config = config
        self.video = video
        self.videos = videos
        self.out_dir = project.workdir / stage.name
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.outputs: list[Path] = []
        self.info: dict[str, Any] = {}
        self._stages = stages
        self._device: str | None = None
        from pipeline.distributed import dist_info

        self.dist = dist_info()

    @property
    def device(self) -> str:
        """``"cuda"`` or ``"cpu"``, resolved from the project's ``device`` setting."""
        if self._device is None:
            if self.project.device == "cpu":
                self._device = "cpu"
            else:
                import torch

                available = torch.cuda.is_available()
                if self.project.device == "cuda" and not available:
                    raise ProjectError(f"{self.project.path}: device: cuda, but no GPU is visible")
                self._device = "cuda" if available else "cpu"
        return self._device

    @property
    def is_main(self) -> bool:
        """Whether this process writes outputs (always, except ranks > 0 under torchrun)."""
        return self.dist.is_main

    def _video_id(self, artifact: Artifact, video_id: str | None) -> str | None:
        if artifact.per_video and video_id is None and self.video is not None:
            return self.video.id
        return video_id

    def path(self, artifact: str, video_id: str | None = None) -> Path:
        """Final path of one of this stage's artifacts."""
        a = self.stage.artifact(artifact)
        return self.out_dir / a.file_name(self._video_id(a, video_id))

    def _upstream(self, stage: str) -> Stage:
        if stage not in self.stage.upstream_for(self.config, self.project):
            raise ArtifactError(
                f"stage {self.stage.name!r} reads {stage!r}, which it does not declare upstream"
            )
        return self._stages[stage]

    def upstream_config(self, stage: str) -> Any:
        """The validated config of an upstream stage (how its outputs were made)."""
        return stage_config(self.project, self._upstream(stage))

    def upstream_path(self, stage: str, artifact: str = "", video_id: str | None = None) -> Path:
        """Path of an upstream stage's artifact (``video_id`` defaults to this stage's video)."""
        up = self._upstream(stage)
        a = up.artifact(artifact)
        return self.project.workdir / up.name / a.file_name(self._video_id(a, video_id))

    def read_table(self, stage: str, artifact: str = "", video_id: str | None = None) -> pa.Table:
        """Read an upstream Parquet artifact, checked against its declared schema."""
        a = self._upstream(stage).artifact(artifact)
        return read_table(self.upstream_path(stage, artifact, video_id), a.spec)

    def iter_table(
        self,
        stage: str,
        artifact: str = "",
        video_id: str | None = None,
        columns: list[str] | None = None,
        batch_rows: int = 65_536,
    ) -> Iterator[pa.Table]:
        """:meth:`read_table` in batches of at most ``batch_rows`` rows, for long videos.

        See :func:`pipeline.store.iter_tables`.
        """
        a = self._upstream(stage).artifact(artifact)
        path = self.upstream_path(stage, artifact, video_id)
        return iter_tables(path, a.spec, columns=columns, batch_rows=batch_rows)

    def read_frame(self, stage: str, artifact: str = "", video_id: str | None = None):
        """:meth:`read_table` as a pandas DataFrame."""
        return self.read_table(stage, artifact, video_id).to_pandas()

    def write_table(self, artifact: str, table: Any, video_id: str | None = None) -> Path:
        """Write one of this stage's Parquet artifacts atomically, checked against its schema."""
        a = self.stage.artifact(artifact)
        if a.spec is None:
            raise ArtifactError(
                f"artifact {artifact!r} of stage {self.stage.name!r} is not Parquet"
            )
        path = write_table(self.path(artifact, video_id), table, a.spec)
        self.record_file(path)
        return path

    def table_writer(
        self,
        artifact: str,
        video_id: str | None = None,
        row_group_rows: int = ROW_GROUP_ROWS,
        row_group_bytes: int = ROW_GROUP_BYTES,
    ) -> TableWriter:
        """A streaming writer (row groups of up to ``row_group_rows`` rows or
        ``row_group_bytes``) for one Parquet artifact, committed on exit."""
        a = self.stage.artifact(artifact)
        if a.spec is None:
            raise ArtifactError(
                f"artifact {artifact!r} of stage {self.stage.name!r} is not Parquet"
            )
        path = self.path(artifact, video_id)
        self.record_file(path)
        return TableWriter(
            path, a.spec, row_group_rows=row_group_rows, row_group_bytes=row_group_bytes
        )

    def record_file(self, path: str | Path) -> None:
        """Register an output file written (atomically) into this stage's folder."""
        path = Path(path).resolve()
        if self.out_dir.resolve() not in path.parents:
            raise ArtifactError(
                f"{path}: stage {self.stage.name!r} may only write into {self.out_dir}"
            )
        if path not in self.outputs:
            self.outputs.append(path)
