"""Fly vs. Fly end to end: import the FlyTracker-format data, run the paper's protocol, print tables.

    python benchmarks/flyvsfly.py --root DIR [--out DIR] [--split train|test]
                                  [--skip-missing-videos] [--set STAGE.KEY=VALUE ...] [--no-classify]

``DIR`` is searched for ``*_track.mat`` / ``*_actions.mat`` pairs with their videos (see
:mod:`pipeline.formats.flyvsfly` for the layout and the split rule; ``.seq`` videos must be
converted to MP4 or frame folders first). The project is written to ``--out`` (default
``runs/flyvsfly``) with the paper's Fly vs. Fly settings (K=10, frame gap 3), then
:mod:`paper_protocol` trains B-KinD and B-KinD-multi, regresses the discovered keypoints onto the
FlyTracker points (%-MSE) and classifies lunge, wing threat, tussle, ... (multi-label MAP over 5
seeds) from pose, +confidence, +covariance features and from the FlyTracker keypoints.
A GPU is recommended.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from paper_protocol import parse_sets, parse_variants, print_tables, protocol  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="Fly vs. Fly folder tree")
    parser.add_argument(
        "--out", type=Path, default=Path("runs/flyvsfly"), help="project folder to write"
    )
    parser.add_argument(
        "--split", choices=["train", "test"], help="split of movies whose path names none"
    )
    parser.add_argument("--skip-missing-videos", action="store_true")
    parser.add_argument("--variants", default="bkind,bkind-multi")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE")
    parser.add_argument(
        "--no-classify",
        action="store_true",
        help="skip the +confidence, +covariance and GT-keypoint classification runs",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from pipeline.formats.flyvsfly import import_flyvsfly

    # Settings are checked before the import, which takes minutes on the full release.
    variants, overrides = parse_variants(args.variants), parse_sets(args.set)
    project = import_flyvsfly(args.root, args.out, args.split, args.skip_missing_videos)
    rows = protocol(project, "flyvsfly", variants, overrides, not args.no_classify)
    print_tables(rows, "flyvsfly")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
