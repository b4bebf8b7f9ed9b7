"""Show each stage x video of a project: fresh, stale (and why) or missing."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")
    parser.add_argument(
        "--verify",
        action="store_true",
        help="read every input and output to check its contents (slow), instead of trusting "
        "an unchanged size and modification time",
    )


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_project
    from pipeline.runner import Runner

    project = load_project(args.project)
    rows = Runner(project, verify=args.verify).status_table()
    width = max([len(r.video or "(project)") for r in rows] + [5])
    print(f"{'stage':<10} {'video':<{width}} status")
    for r in rows:
        print(f"{r.stage:<10} {r.video or '(project)':<{width}} {r.label}")
    return 0
