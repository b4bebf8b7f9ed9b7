"""The ``bkind`` command line: one module per command, imported when its parser is built.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int`` and keeps its
heavy imports (torch, OpenCV, ...) inside ``run``, so ``bkind --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("bkind.commands.demo", "run every stage on an embedded synthetic dataset"),
    "synth": ("bkind.commands.synth", "write a synthetic multi-animal dataset with ground truth"),
    "run": ("bkind.commands.run", "run the stale stages of a project"),
    "predict": ("bkind.commands.predict", "apply a trained project to a new video (no training)"),
    "status": ("bkind.commands.status", "show which stage x video artifacts are fresh"),
    "check": ("bkind.commands.check", "check a project's files and inputs without running"),
    "export": ("bkind.commands.export", "export discovered keypoints (DeepLabCut, SLEAP, video)"),
    "import": ("bkind.commands.import_", "import another tool's keypoints, labels and videos"),
    "submit": ("bkind.commands.submit", "write (and submit) a SLURM array job for a stage"),
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per available command."""
    from pipeline import __version__

    parser = argparse.ArgumentParser(
        prog="bkind",
        description="Self-supervised per-animal keypoints and behaviour classification.",
    )
    parser.add_argument("--version", action="version", version=f"bkind-multi {__version__}")
    _add_log_options(parser, "")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:
                continue  # command not part of this installation
            raise
        p = sub.add_parser(
            name,
            help=help_text,
            description=(mod.__doc__ or help_text).strip(),
            # The docstrings are wrapped already and their bullet lists must stay lists.
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        _add_log_options(p, "_after")
        p.set_defaults(_module=mod)
    return parser


def _add_log_options(parser: argparse.ArgumentParser, suffix: str) -> None:
    # The same -v/-q before and after the command (``bkind -q run P`` = ``bkind run P -q``).
    # After it they go to their own destinations: a sub-parser's values would otherwise
    # replace, not add to, the ones given before the command.
    parser.add_argument(
        "-v",
        "--verbose",
        dest=f"verbose{suffix}",
        action="count",
        default=0,
        help="more logging (-vv: debug)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        dest=f"quiet{suffix}",
        action="store_true",
        help="only warnings and errors, no bars",
    )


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
    """Entry point of the ``bkind`` console script.

    Exit codes: 0 success; 1 an error in the input or request (:class:`~pipeline.errors.
    BkindError`, or a file that does not exist), shown as one line ``bkind: error: ...``
    (``-vv`` adds the traceback); 2 a usage error; 70 (:data:`~pipeline.errors.EXIT_BUG`) any
    other exception, which is a bug: its traceback is shown, then one line that says so; 130
    interrupted; 141 the reader of the output went away (``bkind status P.yaml | head -1``).
    """
    # Arrow's default allocator (mimalloc in the wheels) keeps what a stage frees: writing an
    # hour of label maps (36 MB) grew the process by 143 MB against 37 MB with the system
    # allocator, so memory grew with the video. Read once, when pyarrow is first imported;
    # a user's own setting wins.
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    setup_logging(args.verbose + args.verbose_after, args.quiet or args.quiet_after)
    from pipeline.errors import EXIT_BUG, BkindError

    try:
        code = int(args._module.run(args) or 0)
        # Flush here, not at interpreter exit, so a closed pipe is handled below.
        sys.stdout.flush()
        return code
    except (BkindError, FileNotFoundError, PermissionError) as exc:
        # A user error: one clear line on stderr, no traceback (-vv shows it).
        logging.getLogger("bkind").debug("traceback", exc_info=True)
        print(f"bkind: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", 1)
    except BrokenPipeError:
        # The reader (head, less) has what it wanted. Point stdout at /dev/null so that the
        # interpreter's own flush at exit does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        print("bkind: interrupted; finished artifacts are kept, the rest is stale", file=sys.stderr)
        return 130
    except Exception as exc:
        traceback.print_exc()
        print(
            f"bkind: internal error: {type(exc).__name__}: {exc} (a bug in bkind-multi, not in "
            "your input: please report it with the traceback above)",
            file=sys.stderr,
        )
        return EXIT_BUG
    finally:
        from pipeline.distributed import shutdown

        shutdown()


if __name__ == "__main__":
    sys.exit(main())
