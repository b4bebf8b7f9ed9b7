"""Run the stale stages of a project, in order (``bkind run PROJECT.yaml``)."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")
    parser.add_argument("--stage", help="re-run only this stage on the cached upstream outputs")
    parser.add_argument("--from", dest="from_", metavar="STAGE", help="re-run from this stage on")
    parser.add_argument("--until", metavar="STAGE", help="stop after this stage")
    parser.add_argument(
        "--force", action="store_true", help="re-run the selected stages even if fresh"
    )
    parser.add_argument("--video", metavar="ID", help="only this video (per-video stages)")
    parser.add_argument("--shard", metavar="I/N", help="only shard I of N (0-based) of the videos")
    parser.add_argument("--dry-run", action="store_true", help="print what would run, and why")
    parser.add_argument(
        "--verify",
        action="store_true",
        help="check the contents of every input and output (slow), not only size and mtime",
    )


def run(args: argparse.Namespace) -> int:
    from bkind.project import Runner, load_project
    from pipeline.runner import parse_shard

    project = load_project(args.project)
    runner = Runner(project, verify=args.verify)
    options = dict(
        from_=args.from_,
        until=args.until,
        force=args.force,
        video=args.video,
        shard=parse_shard(args.shard) if args.shard else None,
    )
    if args.dry_run:
        plan = runner.plan(stage=args.stage, **options)
        if not plan:
            print("nothing to do: everything selected is fresh")
        for st, vid, reason in plan:
            print(f"would run {st.name:<10} {vid or '(all videos)':<24} {reason}")
        return 0
    manifests = runner.run(stage=args.stage, **options)
    log.info("ran %d unit(s); outputs under %s", len(manifests), project.workdir)
    return 0
