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
area thresholds, ``disable_contrastive = true`` (an earlier, unrecorded try found its
contrastive step unfinished after 10 min on 300 frames on a 2-core CPU; the accumulation
protocol of the identification network is used instead), trajectories as ``.npy``. Each
idtracker.ai run is killed after ``--timeout`` seconds (its row then reads "failed"); the
idtracker.ai version is read from ``idtrackerai --version``.

Usage::

    nice -n 10 .venv/bin/python benchmarks/idtracker_compare.py --frames 1800 \\
        --cases fly_pair_3000 still_start [--idtracker ../idt-venv/bin/idtrackerai]

Writes the table to ``benchmarks/results/idtracker_compare.md``; work files (held videos,
idtracker.ai sessions, our masks) under ``runs/idtracker_compare/`` (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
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

    In every frame the track points are matched one to one to the labelled animals: the most
    pairs within ``gate``, then the least total distance; pairs further apart than ``gate``
    are left unmatched. The identities are then mapped to the animals by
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
        # Pairs beyond the gate cost more than any set of pairs within it, so the matching
        # takes as many pairs within the gate as it can (then the least total distance).
        cost = np.where(d <= gate, d, gate * (len(a) + len(k) + 1))
        for r, c in zip(*linear_sum_assignment(cost), strict=True):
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


def idtracker_params(video: Path, frames: int, work: Path, name: str) -> str:
    """The ``params.toml`` text for tracking the first ``frames`` frames of ``video``."""
    return (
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


def idtracker_version(exe: str, cwd: Path) -> str:
    """The version ``idtrackerai --version`` prints (``idtracker.ai X.Y.Z``), or ``"?"``.

    Run in ``cwd``: idtracker.ai writes its ``idtrackerai.log`` in the working folder.
    """
    import re

    env = dict(os.environ, IDTRACKERAI_DISABLE_ANALYTICS="1", QT_QPA_PLATFORM="offscreen")
    try:
        out = subprocess.run(
            [exe, "--version"], capture_output=True, text=True, env=env, timeout=120, cwd=cwd
        )
    except (OSError, subprocess.TimeoutExpired):
        return "?"
    # Its log lines come first ("Welcome to idtracker.ai X.Y.Z", and others).
    m = re.search(r"idtracker\.ai (\d+\.\d+\S*)", out.stdout + out.stderr)
    return m.group(1) if m else "?"


@dataclass
class IdtrackerRun:
    """One idtracker.ai run: trajectories file (None where it wrote none), seconds, outcome."""

    trajectories: Path | None
    seconds: float
    returncode: int | None  # None: killed at the timeout
    log: Path


def run_idtracker(
    exe: str, video: Path, frames: int, work: Path, name: str, timeout: float
) -> IdtrackerRun:
    """Track the first ``frames`` frames of ``video`` with idtracker.ai, killed after ``timeout`` s."""
    work.mkdir(parents=True, exist_ok=True)
    session = work / f"session_{name}"
    if session.exists():
        import shutil

        shutil.rmtree(session)
    params = work / f"{name}.toml"
    params.write_text(idtracker_params(video, frames, work, name))
    env = dict(os.environ, IDTRACKERAI_DISABLE_ANALYTICS="1", QT_QPA_PLATFORM="offscreen")
    log = work / f"{name}.log"
    t = time.perf_counter()
    with log.open("w") as fh:
        # In its own process group, so that a timeout also ends its worker processes.
        proc = subprocess.Popen(
            [exe, "--load", str(params), "--track"],
            cwd=work,
            env=env,
            stdout=fh,
            stderr=fh,
            start_new_session=True,
        )
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            import signal

            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = None
    seconds = time.perf_counter() - t
    # The return code is kept but not trusted: the trajectories file is the check.
    out = session / "trajectories" / "trajectories.npy"
    return IdtrackerRun(out if out.exists() else None, seconds, rc, log)


def frames_of(trajectories: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` frames of an (F, K, 2) array, NaN-padded where it has fewer."""
    t = np.asarray(trajectories, float)[:n]
    if len(t) < n:
        t = np.concatenate([t, np.full((n - len(t), *t.shape[1:]), np.nan)])
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "flies"))
    ap.add_argument("--cases", nargs="+", default=["fly_pair_3000", "still_start"])
    ap.add_argument("--frames", type=int, default=None, help="first N frames of each case")
    ap.add_argument("--hold", type=int, default=1500)
    ap.add_argument(
        "--idtracker",
        default="idtrackerai",
        help="idtracker.ai's command, from its own virtual environment "
        "(e.g. ../idt-venv/bin/idtrackerai; default: idtrackerai on the PATH)",
    )
    ap.add_argument(
        "--timeout", type=float, default=1800.0, help="seconds before an idtracker.ai run is killed"
    )
    ap.add_argument("--work", default=str(ROOT / "runs" / "idtracker_compare"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "idtracker_compare.md"))
    args = ap.parse_args(argv)
    if shutil.which(args.idtracker) is None:
        raise SystemExit(
            f"--idtracker {args.idtracker}: no such command; install idtracker.ai in a virtual "
            "environment of its own (pip install idtrackerai) and name its idtrackerai"
        )

    from benchmarks.segment_flies import VIDEOS, segment, thorax_analysis_h5
    from benchmarks.segment_resting import held_video, score, shifted_points
    from pipeline.video import probe

    data, work = Path(args.data).resolve(), Path(args.work).resolve()
    src, truth_file = data / VIDEOS["fly_pair_3000"][0], data / VIDEOS["fly_pair_3000"][1]
    gate = 0.5 * body_length(truth_file)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    work.mkdir(parents=True, exist_ok=True)
    version = idtracker_version(args.idtracker, work)
    idt_name = f"idtracker.ai {version}"
    lines = [
        "| case | frames | tool | wall s | frames/s | idtracker / ours (time) | "
        "point identity consistency | matched | every animal given | ID switches | "
        "mask identity (ours) | load average at start |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    notes = []
    records = []

    def write_tables() -> None:
        """The table and the records so far (after every case, so a cut-short run keeps its cases)."""
        load = os.getloadavg()
        header = (
            f"Commit {commit}, {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; {cpu_name()}, "
            f"{os.cpu_count()} CPU cores, shared (load average {load[0]:.1f} at the end); "
            f"{idt_name}; gate {gate:.1f} px (half the median SLEAP head-abdomen length); "
            f"idtracker.ai timeout {args.timeout:.0f} s.\n"
        )
        params = idtracker_params(Path("<video>"), "<frames>", Path("<work>"), "<case>")
        text = (
            "## Segment and idtracker.ai side by side\n\n"
            + header
            + "\n"
            + "\n".join(lines)
            + "\n"
            + "".join(f"\n{note}\n" for note in notes)
            + "\nidtracker.ai settings (`params.toml`, run as `idtrackerai --load params.toml --track`):"
            + "\n\n```toml\n"
            + params
            + "```\n"
        )
        print(text)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        (work / "results.json").write_text(json.dumps(records, indent=1, default=str) + "\n")

    for case in args.cases:
        points = thorax_analysis_h5(truth_file)
        label = case if case == "fly_pair_3000" else f"{case} (hold {args.hold})"
        if case == "fly_pair_3000":
            video = src
        else:
            held = work / f"fly_pair_3000_{case}_hold{args.hold}.avi"  # cached per hold
            video, index = held_video(src, held, case, args.hold)
            points = shifted_points(points, index)
        total = probe(video).n_frames
        n = total if args.frames is None else min(args.frames, total)
        truth = truth_array(points, n)

        load_ours = os.getloadavg()[0]
        out_dir = work / "ours" / case
        t = time.perf_counter()
        info = segment(video, out_dir, stop=n)
        ours_s = time.perf_counter() - t
        ours = point_identity(
            ours_array(out_dir / f"{video.stem}.tracks.parquet", n, 2), truth, gate
        )
        mask = score(info, points[points["frame"] < n])

        load_idt = os.getloadavg()[0]
        run = run_idtracker(
            args.idtracker, video, n, work / "idtracker", case, timeout=args.timeout
        )
        idt, accuracy = None, None
        if run.trajectories is not None:
            d = np.load(run.trajectories, allow_pickle=True).item()
            idt = point_identity(frames_of(d["trajectories"], n), truth, gate)
            accuracy = d.get("estimated_accuracy")
        else:
            why = (
                f"killed after {args.timeout:.0f} s"
                if run.returncode is None
                else f"exited {run.returncode}"
            )
            log = run.log.relative_to(ROOT) if run.log.is_relative_to(ROOT) else run.log
            notes.append(f"{case}: idtracker.ai wrote no trajectories ({why}); log {log}")
            print(notes[-1], flush=True)

        # A run killed at the timeout gives lower bounds: its time and ratio read ">...".
        bound = ">" if run.returncode is None else ""
        ratio = f"{bound}{run.seconds / ours_s:.1f}x"
        for tool, secs, r, m, load, b in (
            ("ours (segment)", ours_s, ours, f"{mask['identity']:.4f}", load_ours, ""),
            (idt_name, run.seconds, idt, "-", load_idt, bound),
        ):
            figures = (
                f"{r.consistency:.4f} | {r.matched:.4f} | {100 * r.all_given:.2f}% | {r.switches}"
                if r is not None
                else "failed | - | - | -"
            )
            lines.append(
                f"| {label} | {n} | {tool} | {b}{secs:.0f} | {'<' if b else ''}{n / secs:.1f} | {ratio} | "
                f"{figures} | {m} | {load:.1f} |"
            )
            print(lines[-1], flush=True)
        records.append(
            {
                "case": case,
                "frames": n,
                "ours_s": ours_s,
                "idtracker_s": run.seconds,
                "idtracker_returncode": run.returncode,
                "load_average_start": {"ours": load_ours, "idtracker": load_idt},
                "ours": ours.__dict__,
                "idtracker": idt.__dict__ if idt is not None else None,
                "mask_identity": mask["identity"],
                "idtracker_estimated_accuracy": accuracy,
            }
        )
        write_tables()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
