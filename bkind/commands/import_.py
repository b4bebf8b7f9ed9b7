"""The ``bkind import`` command: one parser for every format of :data:`pipeline.formats.IMPORTS`.

``bkind import FORMAT SRC --out DIR [options]``: the formats, what ``SRC`` is for each, their
synopsis lines and their options all come from the registry, so this module names no format.
An option that the chosen format does not take, or a required one left out, is a usage error
that names the format; the format's ``run_import`` then writes the project.
"""

from __future__ import annotations

import argparse

from pipeline.formats import IMPORTS, ImportFormat, ImportOption

WRITES = """\
Writes DIR/project.yaml, ground-truth keypoints (DIR/gt/<id>.keypoints.parquet), behaviour
labels (DIR/labels/<id>.parquet) and DIR/sources.csv (video id -> source). CalMS21 and Fly vs.
Fly projects get the paper's stage settings. Importing into a folder that already has a
project.yaml adds (or replaces) the imported videos and keeps the rest."""


def _description() -> str:
    """The help's description: the formats in prose, one synopsis per format, what is written."""
    titles = [f.title for f in IMPORTS]
    names = titles[0] if len(titles) == 1 else f"{', '.join(titles[:-1])} or {titles[-1]}"
    lines = []
    for f in IMPORTS:
        prefix = f"  bkind import {f.name} "
        first, *rest = f.usage.split("\n")
        lines += [prefix + first, *(" " * len(prefix) + r for r in rest)]
    synopsis = "\n".join(lines)
    return f"Import {names} data into a canonical project.\n\n{synopsis}\n\n{WRITES}"


def _options() -> dict[str, tuple[ImportOption, dict[str, list[str]]]]:
    """Every format option by flag: its first declaration, and the formats per help text.

    Options are in the order they first appear in the registry.
    """
    merged: dict[str, tuple[ImportOption, dict[str, list[str]]]] = {}
    for fmt in IMPORTS:
        for opt in fmt.options:
            first, helps = merged.setdefault(opt.flag, (opt, {}))
            if opt.argparse_kwargs() != first.argparse_kwargs():
                raise ValueError(f"import formats declare {opt.flag} differently")
            helps.setdefault(opt.help, []).append(fmt.name)
    return merged


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = _description()
    parser.add_argument("format", choices=[f.name for f in IMPORTS], help="source format")
    parser.add_argument("src", help="; ".join(f"{f.name}: {f.source}" for f in IMPORTS))
    parser.add_argument(
        "--out", required=True, metavar="PROJECT_DIR", help="project folder to write"
    )
    for flag, (opt, helps) in _options().items():
        text = "; ".join(f"{'/'.join(names)}: {h}" for h, names in helps.items())
        parser.add_argument(flag, help=text, **opt.argparse_kwargs())


def _given(value: object) -> bool:
    # Flags (store_true) default to False, every other option to None.
    return value is not None and value is not False


def _check_options(args: argparse.Namespace, fmt: ImportFormat) -> str | None:
    """A message for a missing required option or one the format does not take, else ``None``."""
    for opt in fmt.options:
        if opt.required and not getattr(args, opt.key):
            return f"bkind import {fmt.name}: {opt.flag} is required"
    taken = {opt.flag for opt in fmt.options}
    for flag, (opt, _) in _options().items():
        if flag not in taken and _given(getattr(args, opt.key)):
            return f"bkind import {fmt.name}: {flag} does not apply to this format"
    return None


def run(args: argparse.Namespace) -> int:
    from bkind.project import load_project
    from pipeline.errors import UsageError

    fmt = next(f for f in IMPORTS if f.name == args.format)
    problem = _check_options(args, fmt)
    if problem:
        raise UsageError(problem)
    path = fmt.function()(args)
    project = load_project(path)
    splits = {s: len(project.split(s)) for s in ("train", "test")}
    print(
        f"wrote {path}: {len(project.videos)} video(s) "
        f"({splits['train']} train, {splits['test']} test), {project.agents} agent(s)"
    )
    print(f"next: bkind run {path}")
    return 0
