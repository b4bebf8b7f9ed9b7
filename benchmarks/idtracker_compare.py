"""Segment stage side by side with idtracker.ai (issue 15) on the shared fly footage.

For each case (``fly_pair_3000`` as it is, and the held-frame cases of
``benchmarks/segment_resting.py``: ``still_start``, ``still_end``, ``still_middle``) it runs
our segment stage (``method: background``, defaults) and idtracker.ai on the same video file
and the same first ``--frames`` frames, times both (wall clock, one after the other in the same
run), and scores both with the same point-based identity measure against the SLEAP thorax
tracks (:func:`point_identity`); our masks also get the mask-based measure of
``segment_resting.py`` (thorax inside the slot's mask).

idtracker.ai runs in a virtual environment of its own (``--idtracker``, its ``idtrackerai``
command), headless: ``idtrackerai --load params.toml --track``. Its settings here:
intensity thresholds (the flies are bright on a dark floor) without background subtraction,
area thresholds, ``disable_contrastive = true`` (its contrastive step did not finish in 10 min
on 300 frames on a 2-core CPU; the accumulation protocol of the identification network is
used instead), trajectories as ``.npy``.

Usage::

    nice -n 10 .venv/bin/python benchmarks/idtracker_compare.py --frames 1800 \\
        --cases fly_pair_3000 still_start [--idtracker /work/idt-venv/bin/idtrackerai]

Writes the table to ``benchmarks/results/idtracker_compare.md``; work files (held videos,
idtracker.ai sessions, our masks) under ``runs/idtracker_compare/`` (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import cpu_name  # noqa: E402


@dataclass
class PointIdentity:
    """Result of :func:`point_identity`.

    Attributes
    ----------
    consistency
        Share of labelled (frame, animal) pairs whose matched track identity in the frame is
        the animal's identity over the video (best global permutation); a labelled pair with
        no track point within the gate counts as a miss.
    matched
        Share of labelled pairs matched to some track point within the gate.
    all_given
        Share of frames in which every track identity has a position.
    switches
        Identity switches: times an animal's matched identity differs from its previous
        matched one, summed over animals.
    mapping
        Animal index -> track identity index.
    labelled
        Number of labelled (frame, animal) pairs.
    """

    consistency: float
    matched: float
    all_given: float
    switches: int
    mapping: dict[int, int]
    labelled: int


def point_identity(pred: np.ndarray, truth: np.ndarray, gate: float) -> PointIdentity:
    """Point-based identity consistency of a tracker's positions against labelled points.

    In every frame the track points are matched one to one to the labelled animals (least
    total distance, pairs further apart than ``gate`` left unmatched; with two animals this is
    each point going to the nearest animal). The identities are then mapped to the animals by
    the one permutation that matches most (frame, animal) pairs over the whole video.

    Parameters
    ----------
    pred
        (F, K, 2) track positions per frame and identity, NaN where the tracker gives none.
    truth
        (F, A, 2) labelled positions per frame and animal (e.g. SLEAP's thorax), NaN where
        unlabelled.
    gate
        Largest distance (pixels) at which a track point can be matched to an animal.

    Returns
    -------
    PointIdentity
    """
    from scipy.optimize import linear_sum_assignment

    pred = np.asarray(pred, float)
    truth = np.asarray(truth, float)
    if pred.shape[0] != truth.shape[0]:
        raise ValueError(f"pred has {pred.shape[0]} frames, truth {truth.shape[0]}")
    n_frames, n_pred = pred.shape[:2]
    n_truth = truth.shape[1]
    assign = np.full((n_frames, n_truth), -1, int)
    for f in range(n_frames):
        a = np.flatnonzero(~np.isnan(truth[f]).any(1))
        k = np.flatnonzero(~np.isnan(pred[f]).any(1))
        if not len(a) or not len(k):
            continue
        d = np.linalg.norm(truth[f, a][:, None] - pred[f, k][None], axis=2)
        for r, c in zip(*linear_sum_assignment(d), strict=True):
            if d[r, c] <= gate:
                assign[f, a[r]] = k[c]
    labelled = ~np.isnan(truth).any(2)
    counts = np.zeros((n_truth, n_pred), np.int64)
    for a in range(n_truth):
        ks = assign[:, a][assign[:, a] >= 0]
        counts[a] += np.bincount(ks, minlength=n_pred)
    rows, cols = linear_sum_assignment(-counts)
    mapping = {int(r): int(c) for r, c in zip(rows, cols, strict=True)}
    hits = sum(int(counts[r, c]) for r, c in mapping.items())
    total = int(labelled.sum())
    switches = 0
    for a in range(n_truth):
        seq = assign[:, a][assign[:, a] >= 0]
        switches += int((seq[1:] != seq[:-1]).sum())
    return PointIdentity(
        consistency=hits / total if total else float("nan"),
        matched=float((assign >= 0).sum() / total) if total else float("nan"),
        all_given=float((~np.isnan(pred).any(2)).all(1).mean()) if n_frames else float("nan"),
        switches=switches,
        mapping=mapping,
        labelled=total,
    )


def truth_array(points: pd.DataFrame, n_frames: int) -> np.ndarray:
    """(F, A, 2) array from a ``frame, track, x, y`` table (tracks sorted), NaN elsewhere."""
    tracks = sorted(points["track"].unique(), key=str)
    out = np.full((n_frames, len(tracks), 2), np.nan)
    p = points[points["frame"] < n_frames]
    ti = p["track"].map({t: i for i, t in enumerate(tracks)}).to_numpy()
    out[p["frame"].to_numpy(), ti] = p[["x", "y"]].to_numpy(float)
    return out


def ours_array(tracks: Path, n_frames: int, n_agents: int) -> np.ndarray:
    """(F, slots, 2) centroids ``cx, cy`` of our tracks table, NaN where the slot is absent."""
    from stages.segment import ABSENT

    t = pd.read_parquet(tracks)
    t = t[(t["frame"] < n_frames) & ((t["flags"] & ABSENT) == 0)]
    out = np.full((n_frames, n_agents, 2), np.nan)
    out[t["frame"].to_numpy(), t["agent"].to_numpy() - 1] = t[["cx", "cy"]].to_numpy(float)
    return out


def body_length(analysis_h5: Path) -> float:
    """Median head-to-abdomen distance (pixels) in a SLEAP analysis HDF5."""
    import h5py

    with h5py.File(analysis_h5, "r") as f:
        tracks = f["tracks"][:]
        nodes = [n.decode() if isinstance(n, bytes) else str(n) for n in f["node_names"][:]]
    h, a = nodes.index("head"), nodes.index("abdomen")
    return float(np.nanmedian(np.linalg.norm(tracks[:, :, h] - tracks[:, :, a], axis=1)))


def run_idtracker(exe: str, video: Path, frames: int, work: Path, name: str) -> tuple[Path, float]:
    """Track the first ``frames`` frames of ``video`` with idtracker.ai; trajectories, seconds."""
    work.mkdir(parents=True, exist_ok=True)
    session = work / f"session_{name}"
    if session.exists():
        import shutil

        shutil.rmtree(session)
    params = work / f"{name}.toml"
    params.write_text(
        f'name = "{name}"\n'
        f'video_paths = ["{video}"]\n'
        "number_of_animals = 2\n"
        "intensity_ths = [70, 255]\n"
        "area_ths = [400, 8000]\n"
        "use_bkg = false\n"
        f"tracking_intervals = [[0, {frames}]]\n"
        f'output_dir = "{work}"\n'
        'trajectories_formats = ["npy"]\n'
        "number_of_parallel_workers = 2\n"
        'data_policy = "trajectories"\n'
        'device = "cpu"\n'
        "disable_contrastive = true\n"
    )
    env = dict(os.environ, IDTRACKERAI_DISABLE_ANALYTICS="1", QT_QPA_PLATFORM="offscreen")
    log = work / f"{name}.log"
    t = time.perf_counter()
    with log.open("w") as fh:
        # idtracker.ai 6.0.14 exits 1 after "Success"; the trajectories file is the check.
        subprocess.run(
            [exe, "--load", str(params), "--track"], cwd=work, env=env, stdout=fh, stderr=fh
        )
    seconds = time.perf_counter() - t
    out = session / "trajectories" / "trajectories.npy"
    if not out.exists():
        raise RuntimeError(f"idtracker.ai wrote no trajectories; see {log}")
    return out, seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "flies"))
    ap.add_argument("--cases", nargs="+", default=["fly_pair_3000", "still_start"])
    ap.add_argument("--frames", type=int, default=None, help="first N frames of each case")
    ap.add_argument("--hold", type=int, default=1500)
    ap.add_argument("--idtracker", default="/work/idt-venv/bin/idtrackerai")
    ap.add_argument("--work", default=str(ROOT / "runs" / "idtracker_compare"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "idtracker_compare.md"))
    args = ap.parse_args(argv)

    from benchmarks.segment_flies import VIDEOS, segment, thorax_analysis_h5
    from benchmarks.segment_resting import held_video, score, shifted_points

    data, work = Path(args.data), Path(args.work)
    src, truth_file = data / VIDEOS["fly_pair_3000"][0], data / VIDEOS["fly_pair_3000"][1]
    gate = 0.5 * body_length(truth_file)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    lines = [
        "| case | frames | tool | wall s | frames/s | idtracker / ours (time) | "
        "point identity consistency | matched | every animal given | ID switches | "
        "mask identity (ours) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    records = []
    for case in args.cases:
        points = thorax_analysis_h5(truth_file)
        if case == "fly_pair_3000":
            video = src
        else:
            video, index = held_video(src, work / f"fly_pair_3000_{case}.avi", case, args.hold)
            points = shifted_points(points, index)
        from pipeline.video import probe

        n = (
            probe(video).n_frames
            if args.frames is None
            else min(args.frames, probe(video).n_frames)
        )
        truth = truth_array(points, n)

        out_dir = work / "ours" / case
        t = time.perf_counter()
        info = segment(video, out_dir, stop=n)
        ours_s = time.perf_counter() - t
        ours = point_identity(
            ours_array(out_dir / f"{video.stem}.tracks.parquet", n, 2), truth, gate
        )
        mask = score(info, points[points["frame"] < n])

        traj, idt_s = run_idtracker(args.idtracker, video, n, work / "idtracker", case)
        d = np.load(traj, allow_pickle=True).item()
        idt = point_identity(d["trajectories"][:n], truth, gate)

        ratio = idt_s / ours_s
        for tool, s, r, m in (
            ("ours (segment)", ours_s, ours, f"{mask['identity']:.4f}"),
            ("idtracker.ai 6.0.14", idt_s, idt, "-"),
        ):
            lines.append(
                f"| {case} | {n} | {tool} | {s:.0f} | {n / s:.1f} | "
                f"{ratio:.1f}x | {r.consistency:.4f} | {r.matched:.4f} | "
                f"{100 * r.all_given:.2f}% | {r.switches} | {m} |"
            )
            print(lines[-1], flush=True)
        records.append(
            {
                "case": case,
                "frames": n,
                "ours_s": ours_s,
                "idtracker_s": idt_s,
                "ours": ours.__dict__,
                "idtracker": idt.__dict__,
                "mask_identity": mask["identity"],
                "idtracker_estimated_accuracy": d.get("estimated_accuracy"),
            }
        )
    load = os.getloadavg()
    header = (
        f"Commit {commit}, {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; {cpu_name()}, "
        f"{os.cpu_count()} CPU cores, shared (load average {load[0]:.1f} at the end); "
        f"gate {gate:.1f} px (half the median SLEAP head-abdomen length).\n"
    )
    text = "## Segment and idtracker.ai side by side\n\n" + header + "\n" + "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)
    (work / "results.json").write_text(json.dumps(records, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
