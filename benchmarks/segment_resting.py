"""Segment benchmark for resting animals: stationary cases made from the shared fly footage.

Two cases are made from ``fly_pair_3000.mp4`` (25 fps, two flies) and its SLEAP tracks:

``still_start``
    Frame 0 held for ``--hold`` frames (default 1500, 60 s), then the real video: the flies
    rest at the start, then walk off (in the background median of most samples).
``still_end``
    The first half of the video, then its last frame held for ``--hold`` frames: the flies
    come to rest for the second half.
``still_middle``
    The first third, its last frame held for ``--hold`` frames, then the rest of the video.

The SLEAP thorax tracks are shifted (and held) to match. For each case, and for the two
shared videos as they are (the regression check), it reports identity consistency (the
thorax-in-slot measure of :func:`evaluation.identity.keypoint_consistency`), the share of
frames with every agent found, ghost-like detections, and the mask-quality warning; the
shared videos also get throughput as a ratio to decode-only (alternating runs).

``still_start`` is where the relinker's drift bug showed (identity 0.896), so it is not a
clean check of that fix; ``still_middle`` was added after the fix and run once, untouched.

Usage::

    nice -n 10 .venv/bin/python benchmarks/segment_resting.py [--data ../shared/data/flies]

Writes the held videos under ``runs/segment_resting/`` (git-ignored) and the table to
``benchmarks/results/segment_resting.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.segment_flies import (  # noqa: E402
    VIDEOS,
    decode_seconds,
    segment,
    thorax_analysis_h5,
    thorax_slp,
)


def held_video(src: Path, out: Path, mode: str, hold: int) -> tuple[Path, np.ndarray]:
    """Write ``src`` with a held frame (see the module docstring); return it and the source map.

    The map gives, for every frame of the new video, the frame of ``src`` it shows.
    """
    import cv2

    from pipeline.video import iter_frames, probe

    info = probe(src)
    n = info.n_frames
    if mode == "still_start":
        index = np.concatenate([np.zeros(hold, int), np.arange(n)])
    elif mode == "still_end":
        half = n // 2
        index = np.concatenate([np.arange(half), np.full(hold, half - 1)])
    elif mode == "still_middle":
        third = n // 3
        index = np.concatenate([np.arange(third), np.full(hold, third - 1), np.arange(third, n)])
    else:
        raise ValueError(f"unknown case {mode!r}")
    if out.exists() and out.with_suffix(".json").exists():
        return out, index
    out.parent.mkdir(parents=True, exist_ok=True)
    # Lossless enough for the benchmark and fast: MJPG at top quality in an AVI container.
    writer = cv2.VideoWriter(
        str(out), cv2.VideoWriter_fourcc(*"MJPG"), info.fps, (info.width, info.height)
    )
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    frames = {}
    need = set(index.tolist())
    for i, rgb in iter_frames(src):
        if i in need:
            frames[i] = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if i >= index.max():
            break
    for i in index:
        writer.write(frames[int(i)])
    writer.release()
    out.with_suffix(".json").write_text(f'{{"frames": {len(index)}}}\n')
    return out, index


def shifted_points(points: pd.DataFrame, index: np.ndarray) -> pd.DataFrame:
    """SLEAP points re-indexed to a held video (``index``: source frame of each new frame)."""
    by_frame = {f: g for f, g in points.groupby("frame")}
    parts = [by_frame[s].assign(frame=t) for t, s in enumerate(index) if s in by_frame]
    return pd.concat(parts, ignore_index=True)


def score(info: dict, points: pd.DataFrame) -> dict:
    """Identity consistency, share of frames with every agent found, and the quality figures.

    The quality figures (ghost-like share, warning) need the segmenter's untracked-foreground
    measure (``info["untracked"]``); they are left out for code from before it (``--base``
    runs of this script in a checkout of an older commit).
    """
    import pyarrow.parquet as pq

    from evaluation.identity import keypoint_consistency

    k = keypoint_consistency(info["masks"], points, 2)
    masks = Path(info["masks"])
    tracks = pq.read_table(masks.with_name(masks.name.replace(".masks", ".tracks")))
    absent = tracks.to_pandas().assign(absent=lambda d: (d["flags"] & 1) > 0)
    out = {
        "identity": k.consistency,
        "covered": k.covered,
        "all_found": float(1 - absent.groupby("frame").absent.any().mean()),
        "ghost_like": float("nan"),
        "warning": "(not measured)",
    }
    if "untracked" in info:
        from evaluation.mask_quality import quality_warning
        from stages.segment.quality import quality_table

        q = quality_table("v", tracks, 2, info["fps"], info["animal_area"], info["untracked"])
        out["ghost_like"] = float(q.column("ghost_like")[0].as_py())
        out["warning"] = quality_warning("v", q) or "-"
    return out


def _child(video: str) -> None:
    """Subprocess entry: segment ``video`` with the code of the current folder; print seconds."""
    import json
    import tempfile

    from benchmarks.segment_flies import segment as run_segment

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        run_segment(Path(video), Path(d))
        print(json.dumps({"seconds": time.perf_counter() - t}))


def paired_throughput(video: Path, other: Path, repeats: int) -> dict[str, list[float]]:
    """Decode-only / segment time ratios of this checkout's code and ``other``'s, alternating.

    Each repeat decodes the video, then segments it in a subprocess run in this checkout and
    in ``other`` (a checkout of another commit) in turn, so both see the same machine load.
    """
    import json

    ratios: dict[str, list[float]] = {"this": [], "other": []}
    for _ in range(repeats):
        for name, root in (("this", ROOT), ("other", other)):
            _, dec = decode_seconds(video)
            out = subprocess.run(
                [
                    sys.executable,
                    str(root / "benchmarks" / "segment_resting.py"),
                    "--child",
                    str(video),
                ],
                check=True,
                capture_output=True,
                text=True,
                cwd=root,
            )
            seconds = json.loads(out.stdout.strip().splitlines()[-1])["seconds"]
            ratios[name].append(dec / seconds)
    return ratios


def flagged_errors(m, flags: np.ndarray) -> tuple[int, int, int]:
    """How many identity errors and ID switches the ``UNCERTAIN`` flag marks.

    Parameters
    ----------
    m
        :func:`evaluation.identity.mask_metrics` result of the video.
    flags
        (F, N) ``tracks.flags`` per frame and slot.

    Returns
    -------
    errors
        (frame, animal) pairs whose slot in the frame's own matching (IoU >= 0.5) is not the
        animal's slot over the video (a swap counts in every frame until it is undone).
    flagged
        How many of them have that slot flagged uncertain in that frame.
    switches_flagged
        How many of the CLEAR-MOT ID switches have the old or the new slot flagged
        uncertain in one of the frames from the animal's last match to the switch.
    """
    from scipy.optimize import linear_sum_assignment

    from stages.segment import UNCERTAIN

    doubt = (flags & UNCERTAIN) > 0
    errors = flagged = switches = 0
    last: dict[int, tuple[int, int]] = {}
    for t, sim in enumerate(m.per_frame_iou):
        for g, p in zip(*linear_sum_assignment(-sim), strict=True):
            if sim[g, p] < 0.5:
                continue
            if p != m.mapping.get(g + 1, 0) - 1:
                errors += 1
                flagged += bool(doubt[t, p])
            if g in last and last[g][0] != p:
                switches += bool(doubt[last[g][1] : t + 1, [last[g][0], p]].any())
            last[g] = (p, t)
    return errors, flagged, switches


def _synth_child(video: str, gt: str, resting: str, agents: str, out: str) -> None:
    """Subprocess entry: segment a synthetic video with this folder's code; print its scores.

    The masks and tracks stay in ``out`` (for looking at where identities switch).
    """
    import json

    import pyarrow.parquet as pq

    from benchmarks.segment_flies import frame_kinds
    from benchmarks.segment_flies import segment as run_segment
    from evaluation.identity import mask_metrics
    from evaluation.mask_quality import quality_warning
    from pipeline.masks import read_masks
    from stages.segment.quality import quality_table

    n = int(agents)
    info = run_segment(Path(video), Path(out), agents=n)
    m = mask_metrics(info["masks"], gt, n)
    table = pq.read_table(Path(out) / f"{Path(video).stem}.tracks.parquet")
    tracks = table.to_pandas()
    quality = quality_table("v", table, n, info["fps"], info["animal_area"], info["untracked"])
    warning = quality_warning("v", quality) or ""  # the line `bkind run` would print
    flags = tracks.pivot(index="frame", columns="agent", values="flags").to_numpy()
    wrong, flagged, switches_flagged = flagged_errors(m, flags)
    _, truth = read_masks(gt)
    own = np.stack([m.per_frame_iou[:, g - 1, m.mapping[g] - 1] for g in range(1, n + 1)], axis=1)
    kinds = frame_kinds(truth, n)
    held = np.repeat(np.load(resting)[:, None], n, axis=1)
    kinds = {k: v & ~held for k, v in kinds.items()} | {"resting": held}
    print(
        json.dumps(
            {
                "iou": [m.iou[k] for k in sorted(m.iou)],
                "kinds": {
                    k: [float(own[v].mean()) if v.any() else None, float(v.mean())]
                    for k, v in kinds.items()
                },
                "idf1": m.idf1,
                "switches": m.id_switches,
                "uncertain": info["uncertain_rows"] / max(1, n * info["frames"]),
                "wrong": wrong,
                "flagged": flagged / wrong if wrong else None,
                "switches_flagged": switches_flagged,
                "warning": ", ".join(
                    kind
                    for kind, words in (
                        ("masks", "masks look wrong"),
                        ("identity", "identities may be swapped"),
                    )
                    if words in warning.lower()
                )
                or "-",
            }
        )
    )


SYNTH_CASES = {  # name -> (agents, arena side in px)
    "pair": (2, 256),
    "group4": (4, 320),
    "group6": (6, 384),
}
"""The synthetic resting + huddle cases: 2 mice at 256x256 (the first table), and groups of
4 and 6 in arenas grown so that the bodies (``body_length`` shrinks as 1 / sqrt(agents)) keep
about the pair's length in pixels (62-72 px) and the floor per animal stays close."""


def synth_rows(
    other: Path | None,
    frames: int,
    seeds: list[int],
    work: Path,
    case: str = "pair",
    video: int = 0,
) -> list[str]:
    """Same-look synthetic mice that rest (first and last third) and huddle (10 s).

    Each video (``synth0<video>`` of each seed, of the ``case`` in :data:`SYNTH_CASES`) is
    segmented by this checkout's code and, with ``other``, by that checkout's.
    """
    import json

    from evaluation.synth import SynthConfig, World, make_dataset

    agents, side = SYNTH_CASES[case]
    rows = []
    for seed in seeds:
        cfg = SynthConfig(
            agents=agents, frames=frames, videos=2, width=side, height=side, seed=seed,
            rest=("start", "end"), huddle_s=10.0,
        )  # fmt: skip
        suffix = "" if case == "pair" else f"_{case}"
        root = work / f"synth_rest_huddle_{frames}_{seed}{suffix}"
        if not (root / "project.yaml").exists():
            make_dataset(root, cfg)
        vid = cfg.video_id(video)
        world = World(cfg, video)
        resting = root / f"{vid}.resting.npy"
        np.save(resting, world.resting)
        path, gt = root / "videos" / f"{vid}.mp4", root / "gt" / f"{vid}.masks.parquet"
        for name, code in (("this", ROOT), ("other", other)):
            if code is None:
                continue
            out = subprocess.run(
                [sys.executable, str(code / "benchmarks" / "segment_resting.py"),
                 "--synth-child", str(path), str(gt), str(resting), str(agents),
                 str(root / f"seg_{vid}_{code.name}")],
                check=True, capture_output=True, text=True, cwd=code,
            )  # fmt: skip
            r = json.loads(out.stdout.strip().splitlines()[-1])
            kinds = " | ".join(
                "-" if v[0] is None else f"{v[0]:.3f} ({v[1]:.0%})" for v in r["kinds"].values()
            )
            label = "this commit" if name == "this" else f"{other.name}"
            flagged = "-" if r.get("flagged") is None else f"{r['flagged']:.0%}"
            iou = " / ".join(f"{x:.3f}" for x in r["iou"])
            rows.append(
                f"| {agents} mice {side}px, seed {seed} {vid}, {label} | {iou} | "
                f"{kinds} | {r['idf1']:.3f} | {r['switches']} ({r['switches_flagged']} flagged) | "
                f"{r['uncertain']:.1%} | {r['wrong']} | {flagged} | {r.get('warning', '(not measured)')} |"
            )
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "flies"))
    ap.add_argument("--hold", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3, help="paired decode / segment runs")
    ap.add_argument("--skip-shared", action="store_true", help="only the held cases")
    ap.add_argument("--only", help="only this held case (still_start, still_end, still_middle)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--synth-child", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument(
        "--synth",
        type=int,
        default=0,
        metavar="FRAMES",
        help="only the synthetic resting + huddle mice, FRAMES per video",
    )
    ap.add_argument("--case", choices=sorted(SYNTH_CASES), default="pair", help="with --synth")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="with --synth")
    ap.add_argument(
        "--video",
        type=int,
        default=0,
        help="with --synth: which video of each seed (0: synth00, the development cases; "
        "1: synth01, held out)",
    )
    ap.add_argument(
        "--pair-with",
        help="a checkout of another commit: only compare throughput on the shared videos, "
        "alternating runs of its code and this one's",
    )
    ap.add_argument("--work", default=str(ROOT / "runs" / "segment_resting"), help="held videos")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "segment_resting.md"))
    args = ap.parse_args()
    if args.child:
        _child(args.child)
        return
    if args.synth_child:
        _synth_child(*args.synth_child)
        return
    data = Path(args.data)
    if args.synth:
        other = Path(args.pair_with).resolve() if args.pair_with else None
        print(
            "| video | mean mask IoU per agent | IoU apart | IoU touching | "
            "IoU one partly hidden | IoU resting | IDF1 | ID switches | uncertain rows | "
            "identity errors | errors flagged uncertain | warning |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|"
        )
        synth_rows(other, args.synth, args.seeds, Path(args.work), args.case, args.video)
        return
    if args.pair_with:
        other = Path(args.pair_with).resolve()
        for name, (v, _) in VIDEOS.items():
            r = paired_throughput(data / v, other, args.repeats)
            print(
                f"| {name} | this {np.median(r['this']):.2f} ({min(r['this']):.2f}-"
                f"{max(r['this']):.2f}) | other {np.median(r['other']):.2f} "
                f"({min(r['other']):.2f}-{max(r['other']):.2f}) |",
                flush=True,
            )
        return
    work = Path(args.work)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    lines = [
        "| video | frames | identity consistency | every agent found | covered | ghost-like | ratio to decode-only | warning |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cases = []
    if not args.skip_shared:
        cases += [(name, data / v, data / t, None) for name, (v, t) in VIDEOS.items()]
    src = data / VIDEOS["fly_pair_3000"][0]
    for mode in ("still_start", "still_end", "still_middle"):
        if args.only and mode != args.only:
            continue
        video, index = held_video(src, work / f"fly_pair_3000_{mode}.avi", mode, args.hold)
        cases.append(
            (
                f"fly_pair_3000 {mode} (hold {args.hold})",
                video,
                data / VIDEOS["fly_pair_3000"][1],
                index,
            )
        )
    for name, video, truth, index in cases:
        points = thorax_analysis_h5(truth) if truth.suffix == ".h5" else thorax_slp(truth)
        if index is not None:
            points = shifted_points(points, index)
        ratio = "-"
        runs = []
        for _ in range(args.repeats if index is None else 1):
            n, dec = decode_seconds(video) if index is None else (0, float("nan"))
            t = time.perf_counter()
            info = segment(video, work / "out")
            runs.append((dec, time.perf_counter() - t))
        if index is None:
            ratios = sorted(a / b for a, b in runs)
            ratio = f"{np.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f})"
        s = score(info, points)
        lines.append(
            f"| {name} | {info['frames']} | {s['identity']:.4f} | {100 * s['all_found']:.2f}% | "
            f"{s['covered']:.4f} | {100 * s['ghost_like']:.1f}% | {ratio} | "
            f"{s['warning']} |"
        )
        print(lines[-1], flush=True)
    load = os.getloadavg()
    header = (
        f"Segment stage on resting flies (`method: background`, defaults), commit {commit}, "
        f"{datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; machine: "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, shared "
        f"(load average {load[0]:.1f} at the end); `nice -n 10`.\n"
    )
    text = "## Segment ingest, resting flies\n\n" + header + "\n" + "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
