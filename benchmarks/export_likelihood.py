"""Exported likelihood against the ecosystem's 0.6 threshold, on finished projects. Prints a table.

    python benchmarks/export_likelihood.py PROJECT.yaml [PROJECT.yaml ...] [--threshold 0.6]

For each video of each project (its ``heatmaps`` stage must be done), the video is exported as
a DeepLabCut csv (``bkind export --format dlc-csv``), read back with pandas, and movement's
``filter_by_confidence`` is applied (emulated: movement needs Python >= 3.12; it keeps a point
when its confidence is >= the threshold). The table gives, per project:

* the share of points kept by the raw softmax peak (the heatmaps table's ``confidence``, what
  the exports carried before) and by the exported likelihood
  (:func:`pipeline.formats.pose.export_likelihood`);
* the share the tool calls confident (its heatmap's widest standard deviation at most 0.739
  times the tolerance of a tenth of a body length: the same points as likelihood >= 0.6) and
  how many of those the filter keeps;
* the median jitter (pixels; the distance of a point from the mean of its previous and next
  frame's positions, a model-free measure of noise) of the kept and of the dropped points, so
  that one sees whether the likelihood separates steady points from noisy ones.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd


def jitter(xy: np.ndarray) -> np.ndarray:
    """(frames, ...) x/y -> distance of each point from the mean of its two neighbours (NaN at ends)."""
    out = np.full(xy.shape[:-1], np.nan)
    mid = xy[1:-1] - 0.5 * (xy[:-2] + xy[2:])
    out[1:-1] = np.linalg.norm(mid, axis=-1)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("projects", nargs="+", type=Path)
    parser.add_argument("--threshold", type=float, default=0.6)
    args = parser.parse_args()

    from bkind.commands.export import body_length, export_video
    from bkind.project import Runner, load_project
    from pipeline.formats.pose import LIKELIHOOD_TOLERANCE
    from pipeline.store import read_table

    rows = []
    for path in args.projects:
        project = load_project(path)
        runner = Runner(project)
        raw, like, conf, kept_conf, j_kept, j_drop = [], [], [], [], [], []
        for video in project.videos:
            with tempfile.TemporaryDirectory() as tmp:
                csv = export_video(project, video, "dlc-csv", Path(tmp))
                df = pd.read_csv(csv, header=[0, 1, 2, 3], index_col=0)
            lik = df.xs("likelihood", level="coords", axis=1).to_numpy()
            xy = np.stack(
                [df.xs(c, level="coords", axis=1).to_numpy() for c in ("x", "y")], axis=-1
            )
            present = np.isfinite(xy).all(-1)
            kept = present & (lik >= args.threshold)  # filter_by_confidence keeps these
            table = read_table(project.workdir / "heatmaps" / f"{video.id}.parquet").to_pandas()
            table = table[np.isfinite(table["x"]) & np.isfinite(table["y"])]
            raw.append((table["confidence"] >= args.threshold).to_numpy())
            lam = (table.var_x + table.var_y) / 2 + np.sqrt(
                ((table.var_x - table.var_y) / 2) ** 2 + table.cov_xy**2
            )
            radius = LIKELIHOOD_TOLERANCE * body_length(runner, video)
            confident = np.sqrt(lam.to_numpy()) <= 0.739 * radius
            conf.append(confident)
            like.append(lik[present])
            kept_conf.append(int(kept.sum()))
            jit = jitter(xy)
            j_kept.append(jit[kept & np.isfinite(jit)])
            j_drop.append(jit[present & ~kept & np.isfinite(jit)])
        raw_all, like_all, conf_all = (np.concatenate(a) for a in (raw, like, conf))
        jk, jd = np.concatenate(j_kept), np.concatenate(j_drop)
        rows.append(
            (
                path.stem,
                len(like_all),
                raw_all.mean(),
                (like_all >= args.threshold).mean(),
                np.median(like_all),
                conf_all.mean(),
                sum(kept_conf) / conf_all.sum() if conf_all.any() else np.nan,
                np.median(jk) if jk.size else np.nan,
                np.median(jd) if jd.size else np.nan,
            )
        )
    t = args.threshold
    print(
        f"| project | points | kept by raw peak >= {t} | kept by likelihood >= {t} | "
        "median likelihood | confident (tool) | confident kept by the filter | "
        "jitter kept (px, median) | jitter dropped (px, median) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r[0]} | {r[1]} | {r[2]:.1%} | {r[3]:.1%} | {r[4]:.3f} | {r[5]:.1%} | "
            f"{'-' if np.isnan(r[6]) else f'{r[6]:.1%}'} | {r[7]:.2f} | {r[8]:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
