"""Project files: load, validate and resolve a ``project.yaml``.

Every error raised here is a :class:`ProjectError` whose message names the file, the key
(as a dotted path such as ``videos[2].split``) and, where there is one, the video id, so a
user can find the mistake without reading a traceback.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pipeline.errors import BkindError
from pipeline.video import Clip

VIDEO_ID_RE = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]*$")
SPLITS = ("train", "test")
DEVICES = ("auto", "cpu", "cuda")


class ProjectError(BkindError):
    """A project file (or a stage section in it) is invalid."""


@dataclass(frozen=True)
class VideoSpec:
    """One video of a project, with paths resolved to absolute paths.

    ``frames``: ``(start, stop)`` when the project uses only frames ``start <= i < stop`` of
    the file (``stop`` ``None``: to the end); that range is then the video, and its frame
    ``start`` is the video's frame 0 in every table.
    """

    id: str
    path: Path
    split: str
    fps: float | None = None
    labels: Path | None = None
    keypoints_gt: Path | None = None
    masks_gt: Path | None = None
    frames: tuple[int, int | None] | None = None

    @property
    def source(self) -> Path | Clip:
        """What the frame readers of :mod:`pipeline.video` take: the path, or its frame range."""
        if self.frames is None:
            return self.path
        return Clip(self.path, self.frames[0], self.frames[1])


@dataclass(frozen=True)
class Project:
    """A validated project file."""

    path: Path
    workdir: Path
    agents: int
    videos: list[VideoSpec]
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    device: str = "auto"

    def video(self, video_id: str) -> VideoSpec:
        """Return the video with this id, or raise :class:`ProjectError`."""
        for v in self.videos:
            if v.id == video_id:
                return v
        known = ", ".join(v.id for v in self.videos)
        raise ProjectError(f"{self.path}: no video with id {video_id!r} (videos: {known})")

    def split(self, split: str) -> list[VideoSpec]:
        """Videos of one split, in project order."""
        return [v for v in self.videos if v.split == split]


_TOP_KEYS = {"workdir", "agents", "videos", "stages", "device"}
_VIDEO_KEYS = {"id", "path", "split", "fps", "labels", "keypoints_gt", "masks_gt", "frames"}


def _unknown_key_error(where: str, key: str, known: set[str] | list[str]) -> ProjectError:
    hint = difflib.get_close_matches(str(key), sorted(known), n=1)
    suggestion = f" (did you mean {hint[0]!r}?)" if hint else ""
    return ProjectError(
        f"{where}: unknown key {key!r}{suggestion}; allowed: {', '.join(sorted(known))}"
    )


def _type_name(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def _alternative_name(t: Any) -> str:
    """How one alternative of a union reads in an error: a type, ``null`` or a literal's values."""
    if t is type(None):
        return "null"
    if typing.get_origin(t) is Literal:
        return " or ".join(repr(a) for a in typing.get_args(t))
    return _type_name(t)


def _check_value(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it (lists become tuples where asked)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for alt in args:
            try:
                return _check_value(value, alt, where)
            except ProjectError as exc:
                errors.append(str(exc))
        names = " or ".join(_alternative_name(a) for a in args)
        raise ProjectError(f"{where}: expected {names}, got {value!r}")
    if tp is type(None):
        if value is None:
            return None
        raise ProjectError(f"{where}: expected null, got {value!r}")
    if origin is Literal:
        if value in args:
            return value
        raise ProjectError(
            f"{where}: must be one of {', '.join(repr(a) for a in args)}, got {value!r}"
        )
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ProjectError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ProjectError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(
                _check_value(v, a, f"{where}[{i}]")
                for i, (v, a) in enumerate(zip(args, value, strict=True))
            )
        item = args[0] if args else Any
        checked = [_check_value(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(checked) if origin is tuple else checked
    if origin is dict:
        if not isinstance(value, dict):
            raise ProjectError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ProjectError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ProjectError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise ProjectError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ProjectError(f"{where}: expected a string, got {value!r}")
    if dataclasses.is_dataclass(tp):
        return config_from_dict(tp, value, where)
    if isinstance(value, tp):
        return value
    raise ProjectError(f"{where}: expected {_type_name(tp)}, got {value!r}")


def config_from_dict(cls: type, data: Any, where: str) -> Any:
    """Build the config dataclass ``cls`` from a YAML mapping, validating keys and types.

    Parameters
    ----------
    cls
        A dataclass whose fields all have defaults (or are given in ``data``).
    data
        The mapping read from YAML (``None`` means "all defaults").
    where
        Prefix for error messages, e.g. ``"project.yaml: stages.discover"``.

    Returns
    -------
    An instance of ``cls``. A dataclass may define ``validate(self, where)`` for checks that
    involve several fields or value ranges; it is called last.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ProjectError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise _unknown_key_error(where, key, set(fields))
        kwargs[key] = _check_value(value, hints[key], f"{where}.{key}")
    missing = [
        n
        for n, f in fields.items()
        if n not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ProjectError(f"{where}: missing required key(s) {', '.join(missing)}")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ProjectError:
            raise
        except ValueError as exc:
            raise ProjectError(f"{where}: {exc}") from exc
    return obj


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key written twice in one mapping.

    Plain YAML loaders keep the last value of a repeated key, so a setting written twice
    would silently take the second value.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            try:
                first = seen.get(key)
            except TypeError:
                continue  # an unhashable key: the constructor below reports it
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} appears twice (lines {first} and {line})"
                )
            seen[key] = line
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: Path) -> Any:
    """The YAML document in ``path``, with duplicate keys refused.

    Raises
    ------
    ProjectError
        Naming ``path`` when it is not text, not valid YAML, or repeats a key (with its lines).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ProjectError(
            f"{path}: not a text (YAML) file: byte {exc.start} cannot be read as UTF-8"
        ) from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ProjectError(f"{path}: not valid YAML: {exc}") from exc


def _regular_file(p: Path, what: str, where: str) -> None:
    """Refuse a path that is not an existing regular file (a device such as /dev/zero)."""
    if not p.exists():
        raise ProjectError(f"{where}: {what} {p} does not exist")
    if not p.is_file():
        raise ProjectError(f"{where}: {what} {p} is not a regular file")


def _resolve(base: Path, value: Any, where: str) -> Path:
    if not isinstance(value, str) or not value:
        raise ProjectError(f"{where}: expected a path string, got {value!r}")
    p = Path(value).expanduser()
    return (p if p.is_absolute() else base / p).resolve()


def _load_video(base: Path, raw: Any, i: int, where: str) -> VideoSpec:
    w = f"{where}: videos[{i}]"
    if not isinstance(raw, dict):
        raise ProjectError(f"{w}: expected a mapping with id, path and split, got {raw!r}")
    vid = raw.get("id")
    if isinstance(vid, str):
        w = f"{where}: videos[{i}] (id {vid!r})"
    for key in raw:
        if key not in _VIDEO_KEYS:
            raise _unknown_key_error(w, key, _VIDEO_KEYS)
    for key in ("id", "path", "split"):
        if key not in raw:
            raise ProjectError(f"{w}: missing required key {key!r}")
    if not isinstance(vid, str) or not VIDEO_ID_RE.match(vid):
        raise ProjectError(
            f"{w}.id: {vid!r} is not a safe video id (letters, digits, '-', '_', '.'; "
            "not starting with a dot); ids become file names"
        )
    split = raw["split"]
    if split not in SPLITS:
        raise ProjectError(f"{w}.split: must be 'train' or 'test', got {split!r}")
    path = _resolve(base, raw["path"], f"{w}.path")
    if not path.exists():
        raise ProjectError(f"{w}.path: video file or frame folder {path} does not exist")
    if not (path.is_file() or path.is_dir()):
        # A device or pipe (e.g. /dev/zero) would make the video reader wait forever.
        raise ProjectError(f"{w}.path: {path} is neither a video file nor a frame folder")
    fps = raw.get("fps")
    if fps is not None:
        fps = _check_value(fps, float, f"{w}.fps")
        if fps <= 0:
            raise ProjectError(f"{w}.fps: must be positive, got {fps}")
    optional = {}
    for key in ("labels", "keypoints_gt", "masks_gt"):
        if raw.get(key) is not None:
            p = _resolve(base, raw[key], f"{w}.{key}")
            _regular_file(p, "file", f"{w}.{key}")
            optional[key] = p
    if raw.get("frames") is not None:
        optional["frames"] = _frame_range(raw["frames"], f"{w}.frames")
    return VideoSpec(id=vid, path=path, split=split, fps=fps, **optional)


def _frame_range(raw: Any, where: str) -> tuple[int, int | None]:
    """``[start, stop]`` (``stop`` may be null) as a checked ``(start, stop)``."""
    bad = ProjectError(
        f"{where}: expected [start, stop] frame numbers (stop exclusive, null for the end), "
        f"got {raw!r}"
    )
    if not isinstance(raw, list | tuple) or len(raw) != 2:
        raise bad
    start, stop = raw
    if isinstance(start, bool) or not isinstance(start, int) or start < 0:
        raise bad
    if stop is not None and (isinstance(stop, bool) or not isinstance(stop, int)):
        raise bad
    if stop is not None and stop <= start:
        raise ProjectError(f"{where}: stop ({stop}) must be greater than start ({start})")
    return int(start), None if stop is None else int(stop)


def load_project(path: str | Path, stages: typing.Sequence[Any]) -> Project:
    """Load and validate a project file.

    Parameters
    ----------
    path
        The YAML file.
    stages
        The stage declarations whose config sections may appear under ``stages:`` (the
        framework does not know which stages exist: :func:`bkind.project.load_project` passes
        the product's). Each section is validated against its stage's config dataclass.

    Raises
    ------
    ProjectError
        For a missing or unparsable file, an unknown key, a wrong type, a missing video file,
        a duplicate or unsafe video id, a split other than train/test or a bad agent count.
    """
    path = Path(path).expanduser().resolve()
    if not path.exists():
        raise ProjectError(f"{path}: project file does not exist")
    if not path.is_file():
        raise ProjectError(f"{path}: project file is not a regular file")
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ProjectError(f"{path}: expected a mapping at the top level, got {type(raw).__name__}")
    where = str(path)
    for key in raw:
        if key not in _TOP_KEYS:
            raise _unknown_key_error(where, key, _TOP_KEYS)
    base = path.parent
    if "workdir" not in raw:
        raise ProjectError(f"{where}: missing required key 'workdir'")
    workdir = _resolve(base, raw["workdir"], f"{where}: workdir")
    if workdir.exists() and not workdir.is_dir():
        raise ProjectError(f"{where}: workdir: {workdir} exists and is not a folder")
    agents = raw.get("agents", 2)
    if not isinstance(agents, int) or isinstance(agents, bool) or agents < 1:
        raise ProjectError(f"{where}: agents: must be a positive integer, got {agents!r}")
    device = raw.get("device", "auto")
    if device not in DEVICES:
        raise ProjectError(f"{where}: device: must be one of {', '.join(DEVICES)}, got {device!r}")
    videos_raw = raw.get("videos")
    if not isinstance(videos_raw, list) or not videos_raw:
        raise ProjectError(f"{where}: videos: expected a non-empty list of videos")
    videos = [_load_video(base, v, i, where) for i, v in enumerate(videos_raw)]
    seen: dict[str, int] = {}
    for i, v in enumerate(videos):
        if v.id in seen:
            raise ProjectError(
                f"{where}: videos[{i}].id: duplicate video id {v.id!r} (also videos[{seen[v.id]}])"
            )
        seen[v.id] = i
    folded: dict[str, int] = {}
    for i, v in enumerate(videos):
        j = folded.setdefault(v.id.casefold(), i)
        if j != i:
            # Their files would be one file on case-insensitive disks (macOS, Windows).
            raise ProjectError(
                f"{where}: videos[{i}].id: video id {v.id!r} differs from {videos[j].id!r} "
                f"(videos[{j}]) only in case; their files would collide on macOS and Windows"
            )
    _check_file_names(videos, stages, where)
    by_name = {s.name: s for s in stages}
    sections = raw.get("stages") or {}
    if not isinstance(sections, dict):
        raise ProjectError(f"{where}: stages: expected a mapping of stage name to settings")
    for name, section in sections.items():
        if name not in by_name:
            raise _unknown_key_error(f"{where}: stages", name, set(by_name))
        config_from_dict(by_name[name].config, section, f"{where}: stages.{name}")
    return Project(
        path=path,
        workdir=workdir,
        agents=agents,
        videos=videos,
        stages={k: dict(v or {}) for k, v in sections.items()},
        device=device,
    )


def _check_file_names(videos: list[VideoSpec], stages: typing.Sequence[Any], where: str) -> None:
    """Refuse a video id whose files would be (or overwrite) another file of a stage folder.

    Per-video artifacts (``<id>.parquet``, ``<id>.manifest.json``, ...) share each stage's
    folder with the stage's own files (``history.parquet``, ``manifest.json``, ...): in a
    global stage that writes both, a video called ``history`` would have its table
    overwritten by the stage's history. Names are compared ignoring case, as
    case-insensitive disks do.
    """
    for stage in stages:
        # file name (case folded) -> (video id or None for the stage itself, its description)
        owners: dict[str, tuple[str | None, str]] = {
            "manifest.json": (None, "the stage's own manifest.json")
        }
        for a in stage.artifacts:
            if not a.per_video:
                name = a.file_name(None)
                owners[name.casefold()] = (None, f"the stage's own {name}")
        for i, v in enumerate(videos):
            names = [a.file_name(v.id) for a in stage.artifacts if a.per_video]
            if stage.per_video:
                names.append(f"{v.id}.manifest.json")
            for name in names:
                owner, what = owners.setdefault(name.casefold(), (v.id, f"video {v.id!r}'s {name}"))
                if owner != v.id:
                    raise ProjectError(
                        f"{where}: videos[{i}].id: video id {v.id!r} is not usable: its file "
                        f"{stage.name}/{name} would be {what}; choose another id"
                    )


def stage_config(project: Project, stage: Any) -> Any:
    """The validated config dataclass of ``stage`` for ``project``."""
    return config_from_dict(
        stage.config, project.stages.get(stage.name), f"{project.path}: stages.{stage.name}"
    )


def config_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as a plain JSON-able dict (tuples become lists)."""
    return dataclasses.asdict(config)
