"""The ``bkind`` command line: one module per command, imported when its parser is built.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int`` and keeps its
heavy imports (torch, OpenCV, ...) inside ``run``, so ``bkind --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("pipeline.cli.demo", "run every stage on an embedded synthetic dataset"),
    "synth": ("pipeline.cli.synth", "write a synthetic multi-animal dataset with ground truth"),
    "run": ("pipeline.cli.run", "run the stale stages of a project"),
    "status": ("pipeline.cli.status", "show which stage x video artifacts are fresh"),
    "check": ("pipeline.cli.check", "check a project's files and inputs without running"),
    "export": ("pipeline.cli.export", "export discovered keypoints (DeepLabCut, SLEAP, video)"),
    "import": ("pipeline.cli.import_", "import CalMS21, Fly vs. Fly, SLEAP or DeepLabCut data"),
    "submit": ("pipeline.cli.submit", "write (and submit) a SLURM array job for a stage"),
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per available command."""
    from pipeline import __version__

    parser = argparse.ArgumentParser(
        prog="bkind",
        description="Self-supervised per-animal keypoints and behaviour classification.",
    )
    parser.add_argument("--version", action="version", version=f"bkind-multi {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)"
    )
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="only warnings and errors, no bars"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:
                continue  # command not part of this installation
            raise
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def setup_logging(verbose: int, quiet: bool) -> None:
    """Log to stderr at a level chosen by ``-v``/``-q``."""
    from pipeline.progress import set_quiet

    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
    if verbose < 1:
        # Library chatter (matplotlib font cache, PIL) is noise at the default level.
        for noisy in ("matplotlib", "PIL", "h5py", "numexpr"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
    set_quiet(quiet)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``bkind`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    setup_logging(args.verbose, args.quiet)
    from pipeline.config import ProjectError
    from pipeline.runner import RunError
    from pipeline.store import ArtifactError

    try:
        return int(args._module.run(args) or 0)
    except (ProjectError, RunError, ArtifactError, FileNotFoundError, ValueError) as exc:
        # A user error: one clear line on stderr, no traceback (-vv shows it).
        logging.getLogger("bkind").debug("traceback", exc_info=True)
        print(f"bkind: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("bkind: interrupted; finished artifacts are kept, the rest is stale", file=sys.stderr)
        return 130
    finally:
        from pipeline.distributed import shutdown

        shutdown()


if __name__ == "__main__":
    sys.exit(main())
