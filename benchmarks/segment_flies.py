"""Segment-stage benchmark on the shared fly videos (and the synthetic world).

For each real video: identity consistency against SLEAP's thorax tracks (share of frames in
which each agent slot's mask contains the same SLEAP track's thorax, after the best global
slot-to-track assignment), throughput as a ratio to decode-only throughput of the same video
in the same run, and peak memory (RSS, in subprocesses) on all frames against the first 300.
Overlay pictures go to ``docs/segment_<video>.png``. The synthetic section scores masks and
identities against exact ground truth.

Usage::

    nice -n 10 .venv/bin/python benchmarks/segment_flies.py [--data ../shared/data/flies]

Prints a markdown table and writes it to ``benchmarks/results/segment.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VIDEOS = {
    "fly_pair_3000": ("fly_pair_3000.mp4", "fly_pair_3000.analysis.h5"),
    "centered_pair_low_quality": ("centered_pair_low_quality.mp4", "centered_pair_predictions.slp"),
}


def thorax_analysis_h5(path: Path) -> pd.DataFrame:
    """Thorax points per frame and track from a SLEAP analysis HDF5 (tracks: T, 2, nodes, F)."""
    import h5py

    with h5py.File(path, "r") as f:
        tracks = f["tracks"][:]
        nodes = [n.decode() if isinstance(n, bytes) else str(n) for n in f["node_names"][:]]
    k = nodes.index("thorax")
    rows = [
        (fr, t, tracks[t, 0, k, fr], tracks[t, 1, k, fr])
        for t in range(tracks.shape[0])
        for fr in range(tracks.shape[3])
    ]
    return pd.DataFrame(rows, columns=["frame", "track", "x", "y"])


def thorax_slp(path: Path) -> pd.DataFrame:
    """Thorax points of tracks 0 and 1 from a SLEAP .slp labels file (predicted points)."""
    import h5py

    with h5py.File(path, "r") as f:
        md = json.loads(f["metadata"].attrs["json"])
        names = [md["nodes"][n["id"]]["name"] for n in md["skeletons"][0]["nodes"]]
        k = names.index("thorax")
        frames, inst, pts = f["frames"][:], f["instances"][:], f["pred_points"][:]
    rows = []
    for fr in frames:
        for i in range(fr["instance_id_start"], fr["instance_id_end"]):
            it = inst[i]
            if it["track"] not in (0, 1):
                continue  # short fragments
            p = pts[it["point_id_start"] + k]
            x, y = (p["x"], p["y"]) if p["visible"] else (np.nan, np.nan)
            rows.append((int(fr["frame_idx"]), int(it["track"]), x, y))
    return pd.DataFrame(rows, columns=["frame", "track", "x", "y"])


def segment(
    video: Path, out_dir: Path, stop: int | None = None, agents: int = 2, **settings
) -> dict:
    """Run the background segmenter on ``video`` (``agents`` slots) into ``out_dir``."""
    from pipeline.masks import MASKS_SCHEMA
    from pipeline.store import TableSpec, TableWriter
    from stages.segment import TRACKS_SCHEMA, SegmentConfig
    from stages.segment.run import segment_video

    out_dir.mkdir(parents=True, exist_ok=True)
    masks = out_dir / f"{video.stem}.masks.parquet"
    tracks = out_dir / f"{video.stem}.tracks.parquet"
    info = segment_video(
        video,
        video.stem,
        agents,
        SegmentConfig(**settings),
        lambda: TableWriter(masks, TableSpec(MASKS_SCHEMA)),
        lambda: TableWriter(tracks, TableSpec(TRACKS_SCHEMA)),
        out_dir,
        stop=stop,
    )
    info["masks"] = str(masks)
    return info


def memory_child(video: str, stop: int | None) -> None:
    """Subprocess entry: segment, then print the peak RSS (MiB) as JSON."""
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        info = segment(Path(video), Path(d), stop)
        seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"peak_mib": peak, "frames": info["frames"], "seconds": seconds}))


def peak_memory(video: Path, stop: int | None) -> dict:
    cmd = [sys.executable, __file__, "--memory-child", str(video)]
    if stop is not None:
        cmd += ["--stop", str(stop)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def decode_seconds(video: Path) -> tuple[int, float]:
    from pipeline.video import iter_frames

    t = time.perf_counter()
    n = sum(1 for _ in iter_frames(video, gray=True))
    return n, time.perf_counter() - t


def overlay(video: Path, masks: Path, out_png: Path, n: int = 4) -> None:
    """A row of frames (including merged ones) with mask outlines and agent ids."""
    import cv2
    import pyarrow.parquet as pq

    from pipeline.masks import decode_label_map
    from pipeline.video import read_frames

    tracks = pd.read_parquet(masks.with_name(masks.name.replace(".masks", ".tracks")))
    merged = sorted(set(tracks.loc[(tracks["flags"] & 2) > 0, "frame"]))
    n_frames = int(tracks["frame"].max()) + 1
    picks = [int(n_frames * 0.1), int(n_frames * 0.5)]
    if merged:
        picks += [merged[len(merged) // 3], merged[2 * len(merged) // 3]]
    picks = sorted(set(picks))[:n]
    imgs = read_frames(video, picks)
    table = pq.read_table(masks, filters=[("frame", "in", picks)]).to_pandas()
    colours = [(255, 80, 80), (80, 220, 80), (80, 160, 255), (255, 220, 60)]
    tiles = []
    for f, img in zip(picks, imgs, strict=True):
        lab = decode_label_map(table.loc[table.frame == f, "labels_png"].iloc[0])
        vis = img.copy()
        for slot in range(1, int(lab.max()) + 1):
            m = (lab == slot).astype(np.uint8)
            cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            c = colours[(slot - 1) % len(colours)]
            cv2.drawContours(vis, cnts, -1, c, max(1, img.shape[0] // 400))
            ys, xs = np.nonzero(m)
            if len(xs):
                scale = img.shape[0] / 500
                cv2.putText(
                    vis,
                    str(slot),
                    (int(xs.mean()) + 8, int(ys.min()) - 4),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    scale,
                    c,
                    max(1, int(2 * scale)),
                    cv2.LINE_AA,
                )
        flag = " merged" if f in merged else ""
        cv2.putText(
            vis, f"frame {f}{flag}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2
        )
        tiles.append(cv2.resize(vis, (384, 384), interpolation=cv2.INTER_AREA))
    cv2.imwrite(str(out_png), cv2.cvtColor(np.hstack(tiles), cv2.COLOR_RGB2BGR))


def frame_kinds(gt: np.ndarray, n: int = 2) -> dict[str, np.ndarray]:
    """Per frame and animal: apart, touching (none of its group hidden), or partly hidden.

    An animal's *group* in a frame is the set of animals linked to it by touching ground-truth
    masks (sharing an edge). Hidden: some animal of the group shows under 80% of its median
    visible area (mounts, attacks, the middle of a huddle); touching: the group has another
    animal; apart: it is alone. With two animals this is the frame's kind for both of them
    whenever they touch.

    Parameters
    ----------
    gt
        (F, H, W) ground-truth label maps, ids 1..n.
    n
        Number of animals.

    Returns
    -------
    ``{"apart", "touch", "hidden"}`` -> (F, n) bool.
    """
    import cv2
    from scipy.sparse.csgraph import connected_components

    area = np.array([[(g == k).sum() for k in range(1, n + 1)] for g in gt], float)
    hidden_own = area < 0.8 * np.median(area, axis=0)
    kernel = np.ones((3, 3), np.uint8)
    hidden = np.zeros_like(hidden_own)
    grouped = np.zeros_like(hidden_own)
    for t, g in enumerate(gt):
        grown = [cv2.dilate((g == k).astype(np.uint8), kernel) > 0 for k in range(1, n + 1)]
        touch = np.array(
            [[a != b and bool((grown[a] & (g == b + 1)).any()) for b in range(n)] for a in range(n)]
        )
        _, comp = connected_components(touch | touch.T, directed=False)
        for c in np.unique(comp):
            members = comp == c
            hidden[t, members] = hidden_own[t, members].any()
            grouped[t, members] = members.sum() > 1
    return {"apart": ~grouped & ~hidden, "touch": grouped & ~hidden, "hidden": hidden}


SYNTH = [  # (body, appearance, segment settings)
    ("mouse", "same", {}),
    ("mouse", "same", {"split_thin": 0.08}),
    ("fly", "same", {}),
    ("mouse", "different", {"polarity": "both"}),
]


def synth_rows(frames: int, seeds: tuple[int, ...] = (0, 1)) -> list[str]:
    import yaml

    from evaluation.identity import mask_metrics
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.masks import read_masks

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for body, appearance, settings in SYNTH:
            for seed in seeds:
                cfg = SynthConfig(
                    agents=2,
                    frames=frames,
                    videos=2,
                    width=256,
                    height=256,
                    seed=seed,
                    appearance=appearance,
                    body=body,
                )
                root = Path(d) / f"{body}_{appearance}_{seed}"
                project = make_dataset(root, cfg)
                for e in yaml.safe_load(project.read_text())["videos"]:
                    video = project.parent / e["path"]
                    info = segment(video, root / "seg", **settings)
                    gt_path = project.parent / e["masks_gt"]
                    m = mask_metrics(info["masks"], gt_path, 2)
                    _, gt = read_masks(gt_path)
                    own = np.stack(
                        [m.per_frame_iou[:, g - 1, m.mapping[g] - 1] for g in (1, 2)], axis=1
                    )
                    kinds = frame_kinds(gt, 2)
                    by_kind = " | ".join(
                        f"{own[sel].mean():.3f} ({sel.mean():.0%})" if sel.any() else "-"
                        for sel in kinds.values()
                    )
                    iou = " / ".join(f"{m.iou[k]:.3f}" for k in sorted(m.iou))
                    how = ", ".join(f"{k} {v}" for k, v in settings.items()) or "defaults"
                    rows.append(
                        f"| {body}, {appearance} look, seed {seed} {e['id']} ({how}) | {iou} | "
                        f"{by_kind} | {m.idf1:.3f} | {m.id_switches} |"
                    )
                    print(rows[-1], flush=True)
    return rows


NOTES = """\
Notes. Synthetic world: bodies keep apart by their width profile, pressing in a little
during contact and overlapping in attacks and mounts; the same-look mouse has ears and tail
darker than the floor. Frame kinds: *apart*, *touching* (the ground-truth masks share an
edge, neither animal hidden) and *one partly hidden* (an animal's visible area is under 80%
of its median: mounts, attacks); the IoU of each kind is the mean over both animals of
their own slot's IoU. What keeps the figures below the issue's 0.9 / 0.99: the partly
hidden frames (7-21% of a clip, IoU 0.19-0.63; the mounted animal's visible part is a
sliver that the split does not recover, and IDF1 counts it unmatched below IoU 0.5), and
the touching frames (IoU 0.83-0.90 for mice: the boundary between two bodies of one colour
comes from shape alone). Apart, a mouse scores 0.92-0.96 (thin tail tips and blurred
edges). Synthetic flies score lower: their light wings are the opposite polarity of their
dark bodies and are lost to the background. The different-look mice (one black, one white)
need `polarity: both`: with `auto` one of the two is never found (IoU 0.00).
Throughput: decode-only and segmentation alternate in one process on the shared machine.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "flies"))
    ap.add_argument("--memory-child")
    ap.add_argument("--stop", type=int)
    ap.add_argument("--synth-frames", type=int, default=300, help="0: no synthetic section")
    ap.add_argument("--repeats", type=int, default=3, help="paired decode / segment runs")
    args = ap.parse_args()
    if args.memory_child:
        memory_child(args.memory_child, args.stop)
        return
    from evaluation.identity import keypoint_consistency

    data = Path(args.data)
    lines = [
        "| video | frames | identity consistency (strict / among covered points) | decode fps | segment fps | ratio | peak RSS all / first 300 (MiB) |",
        "|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as d:
        for name, (vname, tname) in VIDEOS.items():
            video = data / vname
            # Decode-only and segmentation alternate, so that both see the same machine
            # load; the ratio is the median of the paired runs.
            runs = []
            for _ in range(args.repeats):
                n, dec = decode_seconds(video)
                t = time.perf_counter()
                info = segment(video, Path(d))
                runs.append((dec, time.perf_counter() - t))
            dec, seg = np.median(runs, axis=0)
            ratios = sorted(a / b for a, b in runs)
            pts = (
                thorax_analysis_h5(data / tname)
                if tname.endswith(".h5")
                else thorax_slp(data / tname)
            )
            k = keypoint_consistency(info["masks"], pts, 2)
            ident = k.consistency / k.covered if k.covered else float("nan")
            mem_all = peak_memory(video, None)
            mem_300 = peak_memory(video, 300)
            overlay(video, Path(info["masks"]), ROOT / "docs" / f"segment_{name}.png")
            lines.append(
                f"| {name} | {n} | {k.consistency:.4f} / {ident:.4f} (covered {k.covered:.4f}) | "
                f"{n / dec:.0f} | {n / seg:.0f} | {np.median(ratios):.2f} "
                f"({ratios[0]:.2f}-{ratios[-1]:.2f}) | "
                f"{mem_all['peak_mib']:.0f} / {mem_300['peak_mib']:.0f} "
                f"(+{100 * (mem_all['peak_mib'] / mem_300['peak_mib'] - 1):.0f}%) |"
            )
            print(lines[-1], flush=True)
            print(
                f"  {name}: timing {info['timing']}, merged rows {info['merged_rows']}", flush=True
            )
    synth = [
        f"| synthetic video ({args.synth_frames} frames) | mean mask IoU per agent "
        "| IoU apart (share of frames) "
        "| IoU touching | IoU one partly hidden | IDF1 | ID switches |",
        "|---|---|---|---|---|---|---|",
        *(synth_rows(args.synth_frames) if args.synth_frames else []),
    ]
    load = os.getloadavg()
    header = (
        f"Segment stage (`method: background`, defaults), {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; "
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, no GPU, "
        f"shared with other jobs (load average {load[0]:.1f} at the end); `nice -n 10`.\n"
    )
    text = (
        "## Segment ingest\n\n" + header + "\n" + "\n".join(lines) + "\n\n"
        "Identity consistency: share of (frame, SLEAP track) pairs whose thorax lies in the mask "
        "of the slot assigned to that track (one global assignment); *covered*: share whose "
        "thorax lies in any agent's mask. Ratio: decode-only time / segment time, same video, "
        f"same run, median (min-max) of {args.repeats} alternating pairs; fps columns are "
        "medians (segment time includes sampling the background). Overlays: "
        + ", ".join(f"`docs/segment_{n}.png`" for n in VIDEOS)
        + ".\n\n"
        + "\n".join(synth)
        + "\n\n"
        + NOTES
    )
    print(text)
    (ROOT / "benchmarks" / "results" / "segment.md").write_text(text)


if __name__ == "__main__":
    main()
