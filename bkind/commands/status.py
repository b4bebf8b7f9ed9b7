"""Show each stage x video of a project: fresh, stale (and why) or missing.

With ``--check`` the exit code says whether everything is fresh (0) or not (1), so a script
can test it; without it, the exit code is 0 whenever the table could be shown.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit 1 when a unit that a run would produce is not fresh (for scripts)",
    )
    parser.add_argument(
        "--verify",
        action="store_true",
        help="read every input and output to check its contents (slow), instead of trusting "
        "an unchanged size and modification time",
    )


def run(args: argparse.Namespace) -> int:
    from bkind.project import Runner, load_project

    project = load_project(args.project)
    runner = Runner(project, verify=args.verify)
    rows = runner.status_table()
    width = max([len(r.video or "(project)") for r in rows] + [5])
    print(f"{'stage':<10} {'video':<{width}} status")
    for r in rows:
        print(f"{r.stage:<10} {r.video or '(project)':<{width}} {r.label}")
    if args.check:
        # Stages a run skips with these settings (e.g. classify without labels) do not count.
        needed = set(runner.prune(runner.order))
        return int(any(r.state != "fresh" for r in rows if r.stage in needed))
    return 0
