"""Speed of the format adapters: imports, exports and the overlay video. Prints a table.

    python benchmarks/formats_speed.py [--data ../shared/data/flies] [--frames 20000]

* ``bkind import sleap`` on the two SLEAP fly files (analysis HDF5 via h5py; .slp via sleap-io);
* ``bkind import calms21`` on a CalMS21-shaped task-1 JSON of ``--frames`` frames (synthetic
  numbers, published layout), with the peak memory of the JSON parse (tracemalloc);
* the DeepLabCut .csv/.h5 and SLEAP analysis writers on a 3000-frame, 2-agent, 10-keypoint
  heatmaps-contract table;
* the overlay video on the first 300 frames of ``fly_pair_3000.mp4`` (1024x1024).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from shared_data import flies  # benchmarks/ is on sys.path when run as a script


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=flies())
    parser.add_argument(
        "--frames", type=int, default=20000, help="frames of the CalMS21-shaped JSON"
    )
    args = parser.parse_args()

    from pipeline.formats.calms21 import import_calms21
    from pipeline.formats.dlc import write_dlc
    from pipeline.formats.overlay_video import write_overlay
    from pipeline.formats.pose import Pose
    from pipeline.formats.sleap import import_sleap, read_sleap, select_tracks, write_analysis_h5

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for src, video in (
            ("fly_pair_3000.analysis.h5", "fly_pair_3000.mp4"),
            ("centered_pair_predictions.slp", "centered_pair_low_quality.mp4"),
        ):
            _, s = timed(import_sleap, args.data / src, args.data / video, tmp / src)
            n = select_tracks(read_sleap(args.data / src)).n_frames
            rows.append((f"import sleap {src}", n, s, n / s, ""))

        rng = np.random.default_rng(0)
        n = args.frames
        seq = {
            "keypoints": rng.uniform(0, 570, (n, 2, 2, 7)).round(2).tolist(),
            "scores": rng.uniform(0, 1, (n, 2, 7)).round(3).tolist(),
            "annotations": rng.integers(0, 4, n).tolist(),
            "metadata": {
                "annotator-id": 0,
                "vocab": {"attack": 0, "investigation": 1, "mount": 2, "other": 3},
            },
        }
        root = tmp / "calms"
        (root / "task1_videos_mp4" / "train").mkdir(parents=True)
        (root / "task1_videos_mp4" / "train" / "seq0.mp4").write_bytes(b"")
        path = root / "calms21_task1_train.json"
        path.write_text(json.dumps({"annotator-id_0": {"task1/train/seq0": seq}}))
        del seq
        mb = path.stat().st_size / 2**20
        tracemalloc.start()
        _, s = timed(import_calms21, root, tmp / "calms_proj")
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        rows.append(
            (
                "import calms21 (synthetic JSON)",
                n,
                s,
                n / s,
                f"{mb:.0f} MB JSON, peak {peak:.0f} MB",
            )
        )

        xy = rng.uniform(0, 1024, (3000, 2, 10, 2))
        pose = Pose(
            xy,
            [f"kp{k}" for k in range(10)],
            ["agent1", "agent2"],
            scores=rng.uniform(0, 1, (3000, 2, 10)),
        )
        for name, fn, out in (
            ("export dlc-csv", write_dlc, tmp / "e.dlc.csv"),
            ("export dlc-h5", write_dlc, tmp / "e.dlc.h5"),
            ("export sleap-h5", write_analysis_h5, tmp / "e.analysis.h5"),
        ):
            _, s = timed(fn, out, pose)
            rows.append((name, 3000, s, 3000 / s, f"{out.stat().st_size / 2**20:.1f} MB"))

        fly = select_tracks(read_sleap(args.data / "fly_pair_3000.analysis.h5"))
        _, s = timed(write_overlay, args.data / "fly_pair_3000.mp4", fly, tmp / "o.mp4", stop=300)
        rows.append(("export video (overlay, 1024x1024)", 300, s, 300 / s, ""))

    print("| operation | frames | seconds | frames/s | note |")
    print("|---|---|---|---|---|")
    for name, n, s, fps, note in rows:
        print(f"| {name} | {n} | {s:.2f} | {fps:.0f} | {note} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
