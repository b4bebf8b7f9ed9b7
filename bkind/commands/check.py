"""Check a project without running anything (``bkind check PROJECT.yaml``).

Loads the project file (keys, types, paths, video ids), opens every video (frame count, size,
the file names of a frame folder) and reads every labels, keypoints_gt and masks_gt file for
its schema, its rows and its frame and coordinate ranges against the video: what ``bkind run``
checks before any stage runs. Exit code 0 when everything is usable (warnings are logged), 1
with one line per bad file otherwise.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")


def run(args: argparse.Namespace) -> int:
    from bkind.project import load_project
    from pipeline.inputs import check_inputs

    project = load_project(args.project)
    result = check_inputs(project, open_videos=True)
    print(
        f"{project.path}: ok: {result['videos']} video(s), {result['files']} side-input file(s) "
        f"checked, {len(result['warnings'])} warning(s)"
    )
    return 0
