"""Decide what is stale and run it.

The unit of work is a stage for one video (per-video stages) or a stage for the whole project
(global stages). A unit is *fresh* when its manifest exists and records the same schema
version, parameter hash, code version and upstream/input hashes as now, and its outputs are
unchanged on disk; otherwise it is *stale* (with the reasons) or *missing*.

Freshness follows contents, not places: inputs are keyed by their path relative to the project
file's folder (:meth:`Runner.input_key`) and outputs by their path in the work directory, each
with a content hash, so a project folder copied or moved elsewhere (a scratch disk, another
machine) stays fresh. A file whose size and mtime are unchanged is trusted without reading it;
``verify`` (``bkind status --verify``, ``bkind run --verify``) reads every file again.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import logging
import os
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.config import Project, ProjectError, VideoSpec, config_dict, stage_config
from pipeline.errors import BkindError
from pipeline.stage import Stage, StageContext
from pipeline.store import (
    MANIFEST_SCHEMA_VERSION,
    HashCache,
    atomic_write_json,
    canonical_json,
    current_hash,
    file_stat,
    hash_file,
    hash_text,
    manifest_file,
    output_record,
    read_manifest,
)

log = logging.getLogger(__name__)


# A hidden temporary of a file NAME: ".NAME." + mkstemp's 8 random characters + a suffix.
_TEMPORARY = re.compile(r"^\.(.+)\.[A-Za-z0-9_]{8}\.(?:tmp|provisional)$")


class RunError(BkindError, RuntimeError):
    """A requested run cannot proceed (e.g. an upstream stage is missing or stale)."""


@dataclass
class UnitStatus:
    """Freshness of one unit (a stage, for one video or for the project)."""

    stage: str
    video: str | None
    state: str  # fresh | stale | missing | running
    reasons: list[str] = field(default_factory=list)
    warning: str | None = None  # what the unit's last run warned about (its manifest's info)

    @property
    def label(self) -> str:
        label = self.state + (f" ({'; '.join(self.reasons)})" if self.reasons else "")
        return label + (f" WARNING: {self.warning}" if self.warning else "")


def parse_shard(text: str) -> tuple[int, int]:
    """Parse ``"I/N"`` (0-based I) into ``(I, N)``."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise RunError(f"--shard: expected I/N with integers, e.g. 0/4, got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise RunError(f"--shard: need 0 <= I < N, got {text!r}")
    return i, n


def shard_videos(videos: Sequence[VideoSpec], shard: tuple[int, int]) -> list[VideoSpec]:
    """Videos of shard ``I`` of ``N``: every N-th video in project order, starting at I.

    The shards of one ``N`` partition the videos: each video is in exactly one.
    """
    i, n = shard
    return list(videos[i::n])


_source_hash_cache: dict[str, str] = {}


def _module_files(name: str) -> list[tuple[str, Path]]:
    """The source files of module or package ``name``, each with its path inside it."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise RunError(f"code module {name!r} of a stage cannot be found")
    origin = Path(spec.origin)
    if spec.submodule_search_locations:
        # Paths, not bare names: a package has several __init__.py files.
        files = sorted(origin.parent.rglob("*.py"))
        return [(f.relative_to(origin.parent).as_posix(), f) for f in files]
    return [(origin.name, origin)]


def code_version(stage: Stage) -> dict[str, str]:
    """Package version plus a hash of the stage's own source files."""
    modules = stage.code or (stage.run.partition(":")[0],)
    key = ",".join(modules)
    if key not in _source_hash_cache:
        parts = []
        for m in modules:
            for rel, f in _module_files(m):
                parts.append((m, rel, hash_file(f)))
        _source_hash_cache[key] = hash_text(canonical_json(parts))
    return {"package": __version__, "source": _source_hash_cache[key]}


def schema_hash(stage: Stage) -> str:
    """Hash of the stage's artifact declarations (names, schemas, layout)."""
    decl = [
        (a.name, a.per_video, a.filename, str(a.schema), str(a.extra_columns))
        for a in stage.artifacts
    ]
    return hash_text(canonical_json([MANIFEST_SCHEMA_VERSION, decl]))


def _release_arrow_memory() -> None:
    """Hand the memory Arrow's pool keeps after a unit back to the system.

    The pool keeps freed buffers for reuse, so what one video's unit (or the input check of an
    hour-long video) read would stay resident under every later one: benchmarks/long_video.py
    measured 65 MB kept after the check of a one-hour video's side inputs.
    """
    import pyarrow as pa

    pa.default_memory_pool().release_unused()


class Runner:
    """Staleness checks and execution for one project and one list of stages.

    Parameters
    ----------
    project
        The loaded project.
    stages
        The stage declarations, in order (the framework does not know which stages exist:
        :class:`bkind.project.Runner` passes the product's).
    check_inputs
        Check the videos' side inputs before each :meth:`run` (see there). ``False`` only
        where the videos are stand-ins that cannot be opened (the tests' toy projects).
    verify
        Read every input and output again to check its contents, instead of trusting an
        unchanged size and modification time (see :class:`HashCache`).
    """

    def __init__(
        self,
        project: Project,
        stages: Sequence[Stage],
        check_inputs: bool = True,
        verify: bool = False,
    ):
        self.check_inputs = check_inputs
        self.project = project
        self.stages = {s.name: s for s in stages}
        self.order = [s.name for s in stages]
        for s in stages:
            for u in s.upstream:
                if u not in self.stages or self.order.index(u) >= self.order.index(s.name):
                    raise RunError(f"stage {s.name!r}: upstream {u!r} must be declared before it")
        project.workdir.mkdir(parents=True, exist_ok=True)
        self.verify = verify
        self.hashes = HashCache(project.workdir / ".input-hashes.json", verify=verify)
        self._base = project.path.parent.resolve()
        self._output_hashes: dict[tuple[str, int, int], str | None] = {}
        self._status: dict[tuple[str, str | None], UnitStatus] = {}

    # ------------------------------------------------------------ units and manifests

    def units(self, stage: Stage, videos: Sequence[VideoSpec] | None = None) -> list[str | None]:
        """Video ids of the units of ``stage`` (``[None]`` for a global stage)."""
        if not stage.per_video:
            return [None]
        return [v.id for v in (videos if videos is not None else self.project.videos)]

    def manifest_path(self, stage: Stage, video: str | None) -> Path:
        return manifest_file(self.project.workdir / stage.name, video)

    def _marker(self, stage: Stage, video: str | None) -> Path:
        return self.manifest_path(stage, video).with_suffix(".running")

    def covered_videos(self, stage: Stage, video: str | None) -> list[VideoSpec]:
        if video is not None:
            return [self.project.video(video)]
        return list(stage.videos(self.project))

    def input_key(self, path: Path) -> str:
        """Manifest key of an input file: its path relative to the project file's folder.

        A file outside that folder keeps its absolute path. Keys (and the content hashes they
        map to) then stay the same when the project's folder is copied or moved.
        """
        path = Path(path).resolve()
        try:
            return f"input:{path.relative_to(self._base).as_posix()}"
        except ValueError:
            return f"input:{path}"

    def output_hash(self, rec: dict[str, Any]) -> str | None:
        """:func:`~pipeline.store.current_hash` of a manifest's output record; under
        ``verify``, each file is read once per size and mtime."""
        if not self.verify:
            return current_hash(rec, self.project.workdir)
        path = self.project.workdir / rec["path"]
        key = (rec["path"], *file_stat(path)) if path.is_file() else (rec["path"], -1, -1)
        if key not in self._output_hashes:
            self._output_hashes[key] = current_hash(rec, self.project.workdir, verify=True)
        return self._output_hashes[key]

    def _inputs(self, stage: Stage, video: str | None) -> tuple[dict[str, str], list[str]]:
        """Current hashes of everything the unit reads, and reasons it cannot be computed."""
        inputs: dict[str, str] = {}
        problems: list[str] = []
        covered = self.covered_videos(stage, video)
        for name in self.active_upstream(stage):
            up = self.stages[name]
            up_units = self.units(up, covered)
            for uv in up_units:
                st = self.status(up, uv)
                tag = name if uv is None else f"{name}/{uv}"
                if st.state != "fresh":
                    problems.append(f"upstream {tag} is {st.state}")
                    continue
                man = read_manifest(self.manifest_path(up, uv)) or {}
                for rec in man.get("outputs", []):
                    inputs[rec["path"]] = self.output_hash(rec) or "missing"
        for v in covered:
            # How a video is read is an input too: a new frame range or frame rate is new data.
            if v.frames is not None:
                inputs[f"frames:{v.id}"] = (
                    f"{v.frames[0]}:{'' if v.frames[1] is None else v.frames[1]}"
                )
            if v.fps is not None:
                inputs[f"fps:{v.id}"] = repr(float(v.fps))
            for p in stage.inputs(self.project, v):
                p = Path(p)
                if not p.exists():
                    problems.append(f"input {p} does not exist")
                    continue
                inputs[self.input_key(p)] = self.hashes.hash(p)
        return inputs, problems

    def expected(self, stage: Stage, video: str | None) -> dict[str, Any]:
        """What a fresh manifest of this unit must record (inputs filled in when computable)."""
        config = stage_config(self.project, stage)
        inputs, problems = self._inputs(stage, video)
        return {
            "schema_version": MANIFEST_SCHEMA_VERSION,
            "schema": schema_hash(stage),
            "params_hash": hash_text(canonical_json(config_dict(config))),
            "code": code_version(stage),
            "inputs": inputs,
            "problems": problems,
            "config": config,
        }

    def status(self, stage: Stage, video: str | None) -> UnitStatus:
        """Freshness of one unit, memoised until something runs."""
        key = (stage.name, video)
        if key in self._status:
            return self._status[key]
        st = self._compute_status(stage, video)
        self._status[key] = st
        return st

    def _compute_status(self, stage: Stage, video: str | None) -> UnitStatus:
        man = read_manifest(self.manifest_path(stage, video))
        marker = self._marker(stage, video)
        if marker.exists():
            info = read_manifest(marker) or {}
            pid = info.get("pid")
            alive = False
            if isinstance(pid, int) and info.get("host") == os.uname().nodename:
                try:
                    os.kill(pid, 0)
                    alive = True
                except OSError:
                    alive = False
            if alive:
                return UnitStatus(stage.name, video, "running", [f"pid {pid}"])
            if info.get("failed"):
                return UnitStatus(
                    stage.name, video, "stale", [f"last run failed: {info['failed']}"]
                )
            return UnitStatus(
                stage.name, video, "stale", [f"interrupted run started {info.get('started', '?')}"]
            )
        if man is None:
            return UnitStatus(stage.name, video, "missing")
        exp = self.expected(stage, video)
        reasons = []
        if man.get("schema_version") != exp["schema_version"] or man.get("schema") != exp["schema"]:
            reasons.append("schema changed")
        if man.get("params_hash") != exp["params_hash"]:
            reasons.append("params changed")
        if man.get("code") != exp["code"]:
            reasons.append("code changed")
        if exp["problems"]:
            reasons.extend(exp["problems"])
        elif man.get("inputs") != exp["inputs"]:
            old, new = man.get("inputs") or {}, exp["inputs"]
            changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            reasons.append(
                "upstream changed: " + ", ".join(changed[:3]) + ("..." if len(changed) > 3 else "")
            )
        for rec in man.get("outputs", []):
            if self.output_hash(rec) != rec["hash"]:
                reasons.append(f"output {rec['path']} modified or missing")
                break
        warning = None if reasons else (man.get("info") or {}).get("warning")
        return UnitStatus(stage.name, video, "stale" if reasons else "fresh", reasons, warning)

    def active_upstream(self, stage: Stage) -> tuple[str, ...]:
        """Upstream stages that ``stage`` reads with the project's settings."""
        return stage.upstream_for(stage_config(self.project, stage), self.project)

    def prune(self, names: list[str]) -> list[str]:
        """Drop stages that no selected stage reads with the project's settings.

        A stage is kept when no selected stage declares it upstream (it is an end product)
        or when a kept stage actually reads it; so discovery is skipped when, for example,
        features come from ground-truth keypoints and evaluation does not score keypoints.
        """
        kept: set[str] = set()
        for name in reversed(names):
            declared_by = [n for n in names if name in self.stages[n].upstream]
            read_by = [n for n in kept if name in self.active_upstream(self.stages[n])]
            if not declared_by or read_by:
                kept.add(name)
        return [n for n in names if n in kept]

    def invalidate(self) -> None:
        """Forget memoised statuses (after a unit ran)."""
        self._status.clear()

    # ------------------------------------------------------------ running

    @contextlib.contextmanager
    def _lock(self, stage: Stage, video: str | None) -> Iterator[None]:
        path = self.manifest_path(stage, video).with_suffix(".lock")
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunError(
                    f"{stage.name}"
                    + (f"/{video}" if video else "")
                    + " is being run by another process"
                ) from None
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def run_unit(self, stage: Stage, video: str | None, forced: bool = False) -> dict[str, Any]:
        """Run one unit now and write its manifest; returns the manifest.

        ``forced`` (``--force``) tells the stage to start afresh: discovery then does not
        resume from its checkpoint.
        """
        exp = self.expected(stage, video)
        if exp["problems"]:
            raise RunError(
                f"cannot run {stage.name}"
                + (f" for {video}" if video else "")
                + ": "
                + "; ".join(exp["problems"])
            )
        covered = self.covered_videos(stage, video)
        from pipeline.distributed import dist_info

        dist = dist_info()
        if dist.enabled and not stage.distributed:
            raise RunError(
                f"stage {stage.name!r} does not run under torchrun (WORLD_SIZE={dist.world_size}); "
                "use torchrun only with --stage discover"
            )
        ctx = StageContext(
            self.project,
            stage,
            exp["config"],
            self.stages,
            video=self.project.video(video) if video is not None else None,
            videos=covered,
            forced=forced,
        )
        if not dist.is_main:
            # Ranks > 0 compute; rank 0 alone writes the marker, outputs and manifest.
            stage.function()(ctx)
            return {}
        with self._lock(stage, video):
            self._remove_temporaries(stage, covered, video)
            started = datetime.now(UTC).isoformat()
            marker = self._marker(stage, video)
            atomic_write_json(
                marker, {"pid": os.getpid(), "host": os.uname().nodename, "started": started}
            )
            t0 = time.perf_counter()
            log.info("running %s%s", stage.name, f" [{video}]" if video else "")
            try:
                stage.function()(ctx)
            except BaseException as exc:
                # Keep the marker so the unit reads as stale, and say why.
                atomic_write_json(
                    marker, {"started": started, "failed": f"{type(exc).__name__}: {exc}"}
                )
                raise
            seconds = time.perf_counter() - t0
            self._check_outputs(stage, ctx, covered)
            base = self.project.workdir
            manifest = {
                "schema_version": MANIFEST_SCHEMA_VERSION,
                "schema": exp["schema"],
                "stage": stage.name,
                "video": video,
                "params_hash": exp["params_hash"],
                "params": json.loads(canonical_json(config_dict(exp["config"]))),
                "code": exp["code"],
                "inputs": exp["inputs"],
                "outputs": [output_record(p, base) for p in sorted(ctx.outputs)],
                "started": started,
                "finished": datetime.now(UTC).isoformat(),
                "seconds": round(seconds, 3),
                "info": ctx.info,
            }
            atomic_write_json(self.manifest_path(stage, video), manifest)
            marker.unlink(missing_ok=True)
        self.hashes.save()
        self.invalidate()
        log.info("finished %s%s in %.1f s", stage.name, f" [{video}]" if video else "", seconds)
        return manifest

    def _remove_temporaries(
        self, stage: Stage, covered: list[VideoSpec], video: str | None
    ) -> None:
        """Delete the temporary files that an interrupted run of this unit left behind.

        Files are written to hidden temporaries next to their final name and moved into place
        (:func:`pipeline.store.atomic_path`: ``.NAME.XXXXXXXX.tmp``; the segment stage spools
        label maps to ``.VIDEO.masks.XXXXXXXX.provisional``); a run killed half-way leaves
        them. The unit's lock is held, so no running process owns them: a global stage owns
        its whole folder; for a per-video unit only that video's file names are matched.
        """
        folder = self.project.workdir / stage.name
        if not folder.is_dir():
            return
        names = {self.manifest_path(stage, video).name}
        for a in stage.artifacts:
            for vid in [v.id for v in covered] if a.per_video else [None]:
                name = a.file_name(vid)
                names.update({name, name.removesuffix(".parquet")})
        candidates = folder.iterdir() if stage.per_video else folder.rglob(".*")
        for f in candidates:
            m = _TEMPORARY.match(f.name)
            if m and (not stage.per_video or m.group(1) in names) and f.is_file():
                log.info("removing %s, left by an interrupted run", f)
                f.unlink(missing_ok=True)

    def _check_outputs(self, stage: Stage, ctx: StageContext, covered: list[VideoSpec]) -> None:
        for a in stage.artifacts:
            if a.optional:
                continue
            ids = [v.id for v in covered] if a.per_video else [None]
            for vid in ids:
                p = ctx.out_dir / a.file_name(vid)
                if p.resolve() not in ctx.outputs:
                    raise RunError(f"stage {stage.name!r} did not write its artifact {p}")

    def plan(
        self,
        stage: str | None = None,
        from_: str | None = None,
        until: str | None = None,
        force: bool = False,
        video: str | None = None,
        shard: tuple[int, int] | None = None,
    ) -> list[tuple[Stage, str | None, str]]:
        """The units that a run would execute, each with the reason, in order.

        Statuses of downstream units assume the upstream units listed before them will
        re-run, so a dry run reports everything a real run would do. A unit counts an
        upstream unit only if it reads it: a global stage that reads the train videos is not
        re-run because a test video's features will be computed.
        """
        names = self._selected(stage, from_, until)
        videos = list(self.project.videos)
        if video is not None:
            videos = [self.project.video(video)]
        if shard is not None:
            videos = shard_videos(videos, shard)
        restricted = video is not None or shard is not None
        will_run: set[tuple[str, str | None]] = set()
        plan = []
        for name in names:
            st = self.stages[name]
            if restricted and not st.per_video:
                if stage == name:
                    raise RunError(
                        f"stage {name!r} works on the whole project: drop --video/--shard"
                    )
                log.info("skipping global stage %s under --video/--shard", name)
                continue
            for vid in self.units(st, videos):
                status = self.status(st, vid)
                forced = force or stage == name or from_ == name
                covered = self.covered_videos(st, vid)
                upstream_runs = [
                    u
                    for u in self.active_upstream(st)
                    if any((u, uv) in will_run for uv in self.units(self.stages[u], covered))
                ]
                if forced:
                    reason = "forced"
                elif status.state != "fresh":
                    reason = status.label
                elif upstream_runs:
                    reason = f"upstream {', '.join(upstream_runs)} will run"
                else:
                    continue
                plan.append((st, vid, reason))
                will_run.add((name, vid))
        return plan

    def _selected(self, stage: str | None, from_: str | None, until: str | None) -> list[str]:
        for opt, val in (("--stage", stage), ("--from", from_), ("--until", until)):
            if val is not None and val not in self.stages:
                raise RunError(f"{opt}: unknown stage {val!r}; stages: {', '.join(self.order)}")
        if stage is not None:
            return [stage]
        lo = self.order.index(from_) if from_ else 0
        hi = self.order.index(until) + 1 if until else len(self.order)
        return self.prune(self.order[lo:hi])

    def run(self, stage: str | None = None, **kwargs: Any) -> list[dict[str, Any]]:
        """Run what is stale (see :meth:`plan` for the options); returns the new manifests.

        Every labels, keypoints_gt and masks_gt file of the videos the run covers is checked
        first (:func:`pipeline.inputs.check_inputs`), so a bad side input fails before any
        stage runs rather than when the stage that reads it starts.
        """
        from pipeline.inputs import check_inputs

        if self.check_inputs:
            check_inputs(self.project, self._restricted_videos(**kwargs))
            _release_arrow_memory()
        if stage is not None:
            st = self.stages[stage] if stage in self.stages else None
            if st is not None:
                for u in self.active_upstream(st):
                    for vid in self.units(self.stages[u], self._restricted_videos(**kwargs)):
                        s = self.status(self.stages[u], vid)
                        if s.state != "fresh":
                            tag = u if vid is None else f"{u}/{vid}"
                            raise RunError(
                                f"--stage {stage}: upstream stage {tag} is {s.label}; run it first "
                                f"(bkind run {self.project.path.name} --until {u})"
                            )
        manifests = []
        planned = self.plan(stage=stage, **kwargs)
        for st, vid, reason in planned:
            current = self.status(st, vid)
            if reason.startswith("upstream") and current.state == "fresh":
                continue  # the upstream re-run produced identical outputs
            log.info("%s%s: %s", st.name, f" [{vid}]" if vid else "", reason)
            manifest = self.run_unit(st, vid, forced=bool(kwargs.get("force")))
            _release_arrow_memory()
            if manifest:
                manifests.append(manifest)
        if not planned:
            log.info("everything is fresh")
        return manifests

    def _restricted_videos(self, video=None, shard=None, **_: Any) -> list[VideoSpec]:
        videos = list(self.project.videos)
        if video is not None:
            videos = [self.project.video(video)]
        if shard is not None:
            videos = shard_videos(videos, shard)
        return videos

    def status_table(self) -> list[UnitStatus]:
        """Status of every unit of every stage, in pipeline order."""
        out = []
        for name in self.order:
            st = self.stages[name]
            for vid in self.units(st):
                try:
                    out.append(self.status(st, vid))
                except ProjectError as exc:
                    out.append(UnitStatus(name, vid, "stale", [str(exc)]))
        return out
