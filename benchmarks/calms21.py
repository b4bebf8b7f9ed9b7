"""CalMS21 end to end: import the published task-1 data, run the paper's protocol, print tables.

    python benchmarks/calms21.py --root DIR [--videos DIR] [--out DIR] [--skip-missing-videos]
                                 [--set STAGE.KEY=VALUE ...] [--variants bkind,bkind-multi]
                                 [--no-classify]

``DIR`` holds ``calms21_task1_train.json`` and ``calms21_task1_test.json`` (the
``task1_classic_classification`` release) and ``task1_videos_mp4/{train,test}/`` (the video
release); ``--videos`` if the videos lie elsewhere. The project is written to ``--out``
(default ``runs/calms21``) with the paper's CalMS21 settings (K=10, 256 px, frame gap 6,
batch 5, lr 1e-3, 2 agents), then :mod:`paper_protocol` trains B-KinD and B-KinD-multi,
regresses the discovered keypoints onto the MARS keypoints (%-MSE) and classifies attack /
investigation / mount with the 1D-conv baseline (MAP over 5 seeds) from pose, +confidence and
+covariance features, and from the ground-truth (MARS) keypoints. A GPU is recommended: the
training set is about 500k frames. For the paper's encoder add
``--set discover.backbone=resnet50 --set discover.width=1.0``.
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
    parser.add_argument(
        "--root", type=Path, required=True, help="folder of the CalMS21 task-1 files"
    )
    parser.add_argument(
        "--videos", type=Path, help="folder in which task1_videos_mp4/ lies (default: --root)"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/calms21"), help="project folder to write"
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
    from pipeline.formats.calms21 import import_calms21

    # Settings are checked before the import, which takes minutes on the full release.
    variants, overrides = parse_variants(args.variants), parse_sets(args.set)
    project = import_calms21(args.root, args.out, args.videos, args.skip_missing_videos)
    rows = protocol(project, "calms21", variants, overrides, not args.no_classify)
    print_tables(rows, "calms21")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
