"""Issue 10 benchmark: do discovered keypoints carry pose on real fly videos, beyond the masks?

For each shared fly video (``../shared/data/flies`` or ``$BKIND_SHARED_DATA/flies``, SLEAP keypoints as ground truth) a
project gets two videos: the first 80% of the frames as a frame folder (``split: train``) and
the whole video (``split: test``), scored on its last 20% only. Every stage runs through
:class:`pipeline.runner.Runner` as in a user's project: the whole video is segmented once
(``method: background``: a 20% clip alone gives a poorer background model, and its
motion-voted head/tail signs go wrong in courtship), both videos import those label maps
(``method: label-png``, so the segment stage still tracks and measures them, heading included),
``discover`` trains on the train clip only, ``heatmaps`` runs on both. Then, per variant, a
bias-free linear regressor (:func:`evaluation.regression.keypoint_regression`) is fitted on the
train clip's frames and scored on the last 20% of the whole video:

* ``bkind_multi``: the discovered per-agent keypoints (the recipe below, ``masking: per_agent``);
* ``bkind``: the single-agent baseline (``masking: none``, whole frames), same steps;
* ``centroid``: mask centroids; ``ellipse``: centroid + cos 2θ, sin 2θ, axes;
* ``bkind_multi+centroid``: both input sets side by side;
* ``untrained``: a control, the ``bkind_multi`` pipeline whose network stays at its random
  initialisation (``lr`` 1e-9: the same steps calibrate the BatchNorm statistics, the weights
  do not move). It measures what heading-aligned crops, gating and soft-argmax give without
  any learning: what the training must add to.

Ground-truth identities are matched to mask slots per clip by the best global assignment of
"the GT thorax lies on slot n's mask" counts (:func:`evaluation.regression.match_gt_agents`).
Besides %-MSE and pixel error (overall and per body part) the script measures whether each
keypoint index stays on one body part over the test frames
(:func:`evaluation.part_consistency.part_consistency`): the share of frames in which its
nearest GT node is its modal node, and its spread (RMS distance from its mean) in the GT body
frame (origin thorax, x axis towards the head). Overlays of test frames go to ``docs/real_flies_<video>_<variant>.png`` and the tables to
``benchmarks/results/real_flies.md``.

    nice -n 10 .venv/bin/python benchmarks/real_flies.py --steps 600 --threads 1
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import platform
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import torch
import yaml
from shared_data import flies  # benchmarks/ is on sys.path when run as a script

from bkind.project import Runner, load_project
from evaluation.part_consistency import part_consistency, point_array
from evaluation.regression import (
    keypoint_regression,
    mask_centroid_inputs,
    mask_ellipse_inputs,
    match_gt_agents,
)
from pipeline.formats.sleap import read_sleap, select_tracks
from pipeline.masks import iter_masks
from pipeline.project_file import write_project_file
from pipeline.video import iter_frames, probe, read_frames
from stages.segment import STAGE as SEGMENT

log = logging.getLogger("real_flies")

DATA = flies()
VIDEOS = {
    "centered_pair": ("centered_pair_low_quality.mp4", "centered_pair_predictions.slp", 15.0),
    "fly_pair_3000": ("fly_pair_3000.mp4", "fly_pair_3000.analysis.h5", 25.0),
}
SLOTS = [1, 2]  # the mask slots of the two flies
TRAIN_FRACTION = 0.8
VAL_FIT = 0.75  # selection score: regression fitted on this share of the train frames

# The recipe under test (issue-10 prototype, see benchmarks/results/real_flies.md): agent-centred
# crops at 64 px rotated to the motion-resolved heading, both frames of a pair cut with the
# window of frame t, logit gating, K=8, gap 3, target at half resolution, reconstruction loss
# only, small rotations and brightness jitter, the other fly painted out of each crop.
RECIPE = {
    "keypoints": 8,
    "masking": "per_agent",
    "gate": "logits",
    "backbone": "small",
    "input": "crop",
    "image_size": 64,
    "align": "heading",
    "crop_window": "same",
    "isolate": True,
    "frame_gap": 3,
    "target_scale": 0.5,
    "recon_loss": "mse",
    "grad_weight": 0.0,
    "separation_weight": 0.0,
    "equivariance_weight": 0.0,
    "augment_rotate": 15.0,
    "augment_brightness": 0.2,
    "batch_size": 16,
    "lr": 0.001,
}
BKIND = {
    "keypoints": 8,
    "masking": "none",
    "backbone": "small",
    "input": "frame",
    "image_size": 128,
    "frame_gap": 3,
    "recon_loss": "mse",
    "batch_size": 8,
    "lr": 0.001,
}


# ------------------------------------------------------------------ data


def _gt_table(pose, video_id: str, start: int, stop: int) -> pd.DataFrame:
    frames_of_pose = pose.frames if pose.frames is not None else np.arange(len(pose.xy))
    sel = (frames_of_pose >= start) & (frames_of_pose < stop)
    xy = pose.xy[sel]
    fr = (frames_of_pose[sel] - start).astype(np.int32)
    rows = []
    for ai, agent in enumerate(pose.agent_names):
        for ki, kp in enumerate(pose.keypoint_names):
            rows.append(
                pd.DataFrame(
                    {
                        "video_id": video_id,
                        "frame": fr,
                        "agent": str(agent),
                        "keypoint": kp,
                        "x": xy[:, ai, ki, 0].astype(np.float32),
                        "y": xy[:, ai, ki, 1].astype(np.float32),
                    }
                )
            )
    return pd.concat(rows)


def prepare(name: str, root: Path) -> dict:
    """The train clip (first 80%, a frame folder) and the test video (the whole video).

    The test video is the whole video, scored on its last 20% only: its masks and headings are
    computed over the whole video, as a user's run would (a heading's head/tail sign is voted by
    the motion over a track, and a 20% clip of courtship alone gets it wrong); the model and the
    regressor only ever see the train clip.
    """
    mp4, gt_file, fps = VIDEOS[name]
    video = DATA / mp4
    info = probe(video)
    split = int(round(TRAIN_FRACTION * info.n_frames))
    pose = select_tracks(read_sleap(DATA / gt_file), 2, str(DATA / gt_file))
    folder = root / "data" / f"{name}_train"
    if not (folder.is_dir() and len(list(folder.glob("*.png"))) == split):
        shutil.rmtree(folder, ignore_errors=True)
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for i, img in iter_frames(video, start=0, stop=split, gray=True):
            cv2.imwrite(str(tmp / f"{i:06d}.png"), img)
        tmp.rename(folder)
    clips = {}
    for part, path, n, first in (
        ("train", folder, split, 0),
        ("test", video, info.n_frames, split),
    ):
        vid = f"{name}_{part}"
        gt_path = root / "data" / f"{vid}.keypoints.parquet"
        _gt_table(pose, vid, 0, n).to_parquet(gt_path, index=False)
        clips[part] = {
            "id": vid,
            "path": str(path),
            "split": part,
            "fps": fps,
            "keypoints_gt": str(gt_path),
            "n": n,
            "first": first,  # first scored frame
        }
    return {
        "clips": clips,
        "width": info.width,
        "height": info.height,
        "nodes": list(pose.keypoint_names),
    }


def segment_full_video(name: str, root: Path, segment: dict, data: dict) -> dict:
    """Segment the whole video once, then write the label maps of both videos as PNGs.

    The train clip's masks must be those of the whole video (the same animals, the same
    background model), so both videos of the benchmark project import these label maps with
    ``method: label-png``: the projects still run the real segment stage (tracking, ellipse,
    heading) on them.
    """
    mp4, _, fps = VIDEOS[name]
    full = root / name / "full"
    full.mkdir(parents=True, exist_ok=True)
    doc = {
        "workdir": "work",
        "agents": 2,
        "device": "cpu",
        "videos": [{"id": name, "path": str(DATA / mp4), "split": "train", "fps": fps}],
        "stages": {"segment": segment},
    }
    write_project_file(full / "project.yaml", doc)
    project = load_project(full / "project.yaml", stages=[SEGMENT])
    Runner(project, [SEGMENT]).run()
    masks = project.workdir / "segment" / f"{name}.masks.parquet"
    label_root = root / "labels"
    done = label_root / f"{name}.done"
    if not done.is_file() or done.read_text() != str(masks.stat().st_mtime_ns):
        clips = list(data["clips"].values())
        for c in clips:
            shutil.rmtree(label_root / c["id"], ignore_errors=True)
            (label_root / c["id"]).mkdir(parents=True)
        for frame, labels in iter_masks(masks):
            for c in clips:
                if frame < c["n"]:
                    cv2.imwrite(str(label_root / c["id"] / f"{frame:06d}.png"), labels)
        done.write_text(str(masks.stat().st_mtime_ns))
    return {"method": "label-png", "source": str(label_root / "{video}")}


def write_project(workdir: Path, data: dict, discover: dict, segment: dict) -> Path:
    workdir.mkdir(parents=True, exist_ok=True)
    videos = [
        {k: c[k] for k in ("id", "path", "split", "fps", "keypoints_gt")}
        for c in data["clips"].values()
    ]
    doc = {
        "workdir": "work",
        "agents": 2,
        "device": "cpu",
        "videos": videos,
        "stages": {"segment": segment, "discover": discover},
    }
    return write_project_file(workdir / "project.yaml", doc)


def run_pipeline(project_path: Path, segment_cache: Path | None) -> tuple[object, float]:
    """Run segment -> discover -> heatmaps; reuse a fresh segment folder when one is given."""
    project = load_project(project_path)
    seg = project.workdir / "segment"
    if segment_cache is not None and segment_cache.is_dir() and not seg.exists():
        shutil.copytree(segment_cache, seg)
    runner = Runner(project)
    t0 = time.process_time()
    runner.run(until="heatmaps")
    return project, time.process_time() - t0


# ------------------------------------------------------------------ evaluation


def gt_by_slot(
    gt: pd.DataFrame, masks: Path, n: int, nodes: list[str], first: int, source: str
) -> tuple[np.ndarray, float]:
    """GT (n, 2, J, 2) pixels ordered by mask slot (best global thorax-on-mask assignment).

    The assignment counts frames ``>= first`` only (the scored frames); returns the GT and the
    share of those counts that agree with it.
    """
    match = match_gt_agents(
        gt[gt["frame"] >= first], None, SLOTS, masks=masks, keypoint="thorax", source=source
    )
    by_slot = gt.assign(agent=gt["agent"].astype(str).map(match.slot_of))
    return point_array(by_slot, n, SLOTS, nodes), match.agreement


def to_matrix(gt: np.ndarray, w: int, h: int) -> np.ndarray:
    y = gt.copy()
    y[..., 0] /= w
    y[..., 1] /= h
    return y.reshape(len(y), -1)


COLOURS = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 212),
    (0, 128, 128),
    (170, 110, 40),
]


def overlay(path: Path, clip: Path, frames: list[int], kp: np.ndarray, zoom: int | None) -> None:
    """Test frames with keypoints (colour = keypoint index; white ring agent 1, black agent 2)."""
    imgs = read_frames(clip, frames)
    tiles = []
    for img, f in zip(imgs, frames, strict=True):
        im = np.ascontiguousarray(img)
        r = 4 if zoom else 3
        for a in range(kp.shape[1]):
            for k in range(kp.shape[2]):
                x, y = kp[f, a, k]
                if np.isfinite(x):
                    cv2.circle(im, (int(round(x)), int(round(y))), r, COLOURS[k % len(COLOURS)], -1)
                    ring = (255, 255, 255) if a == 0 else (0, 0, 0)
                    cv2.circle(im, (int(round(x)), int(round(y))), r, ring, 1)
        if zoom:
            pts = kp[f].reshape(-1, 2)
            pts = pts[np.isfinite(pts).all(1)]
            cx, cy = (pts.mean(0) if len(pts) else np.array(im.shape[1::-1]) / 2).astype(int)
            half = zoom // 2
            x0 = int(np.clip(cx - half, 0, im.shape[1] - zoom))
            y0 = int(np.clip(cy - half, 0, im.shape[0] - zoom))
            im = cv2.resize(
                im[y0 : y0 + zoom, x0 : x0 + zoom], (384, 384), interpolation=cv2.INTER_AREA
            )
        cv2.putText(
            im, f"test frame {f}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1
        )
        tiles.append(im)
    out = cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", out)
    tmp = path.with_suffix(".tmp.png")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(path)


# ------------------------------------------------------------------ main


def evaluate_video(name: str, args, results: list, parts: dict, consist: dict) -> None:
    root = args.workdir
    data = prepare(name, root)
    w, h, nodes = data["width"], data["height"], data["nodes"]
    clips = data["clips"]
    seg_cfg = segment_full_video(name, root, {"method": "background"}, data)
    recipe = {**RECIPE, **args.recipe}
    variants = {
        "bkind_multi": recipe,
        "bkind": dict(BKIND),
        "untrained": {**recipe, "lr": 1e-9},
    }
    per_epoch = max(1, args.steps // args.epochs)
    for v in variants.values():
        # a number of steps: a CPU runs them all (steps: auto stops at 600 there)
        v.update(steps=args.epochs * per_epoch, steps_per_epoch=per_epoch, seed=args.seed)
    heat: dict[str, dict[str, np.ndarray]] = {}
    cpu: dict[str, float] = {}
    seg_cache = None
    project = None
    for vname, dcfg in variants.items():
        if args.only and vname not in args.only:
            continue
        pdir = root / name / (vname + args.tag)
        proj_path = write_project(pdir, data, dcfg, seg_cfg)
        project, cpu[vname] = run_pipeline(proj_path, seg_cache)
        seg_cache = project.workdir / "segment"
        heat[vname] = {}
        for part, c in clips.items():
            t = pq.read_table(project.workdir / "heatmaps" / f"{c['id']}.parquet").to_pandas()
            agents = SLOTS if dcfg["masking"] == "per_agent" else [0]
            heat[vname][part] = point_array(t, c["n"], agents, range(dcfg["keypoints"]))
    assert project is not None
    seg_dir = project.workdir / "segment"
    gts, tracks, agree = {}, {}, {}
    for part, c in clips.items():
        gt = pd.read_parquet(c["keypoints_gt"])
        gts[part], agree[part] = gt_by_slot(
            gt, seg_dir / f"{c['id']}.masks.parquet", c["n"], nodes, c["first"], c["keypoints_gt"]
        )
        tracks[part] = pq.read_table(seg_dir / f"{c['id']}.tracks.parquet").to_pandas()
    log.info(
        "%s: GT thorax on the assigned mask slot: train %.3f, test %.3f",
        name,
        agree["train"],
        agree["test"],
    )
    inputs: dict[str, dict[str, np.ndarray]] = {}
    for part, c in clips.items():
        fr = np.arange(c["n"])
        d = {
            "centroid": mask_centroid_inputs(tracks[part], fr, (w, h), SLOTS)[0],
            "ellipse": mask_ellipse_inputs(tracks[part], fr, (w, h), SLOTS)[0],
        }
        for vname, hv in heat.items():
            kp = hv[part] / np.array([w, h])
            d[vname] = kp.reshape(c["n"], -1)
        if "bkind_multi" in heat:
            d["bkind_multi+centroid"] = np.concatenate([d["bkind_multi"], d["centroid"]], 1)
        for key, m in d.items():
            inputs.setdefault(key, {})[part] = m[c["first"] :]
        gts[part] = gts[part][c["first"] :]
    part_names = [n for _ in range(2) for n in nodes]
    base = None
    for key in ["centroid", "ellipse", "bkind", "untrained", "bkind_multi", "bkind_multi+centroid"]:
        if key not in inputs:
            continue
        r = keypoint_regression(
            inputs[key]["train"],
            to_matrix(gts["train"], w, h),
            inputs[key]["test"],
            to_matrix(gts["test"], w, h),
            (w, h),
            part_names,
            name=f"{name}/{key}",
        )
        # The selection score: train frames only (fit on the first 75%, score the rest), so
        # settings can be chosen without looking at the test frames.
        xt, yt = inputs[key]["train"], to_matrix(gts["train"], w, h)
        cut = int(VAL_FIT * len(xt))
        val = keypoint_regression(
            xt[:cut], yt[:cut], xt[cut:], yt[cut:], (w, h), part_names, name=f"{name}/{key}/val"
        )
        base = r.pct_mse if key == "centroid" else base
        vcpu = cpu.get(key.split("+")[0])
        results.append(
            dict(
                video=name,
                variant=key,
                pct_mse=r.pct_mse,
                val_pct_mse=val.pct_mse,
                px=r.pixel_error,
                vs_centroid=100 * (r.pct_mse / base - 1),
                cpu_min=None if vcpu is None else vcpu / 60,
                n_test=r.n_test,
                dropped=r.dropped_test,
            )
        )
        parts[(name, key)] = r.per_part.set_index("keypoint")["pixel_error"]
    test = clips["test"]
    show = np.linspace(test["first"] + 10, test["n"] - 10, 4).round().astype(int).tolist()
    zoom = 256 if w > 512 else None
    for vname, hv in heat.items():
        consist[(name, vname)] = part_consistency(hv["test"][test["first"] :], gts["test"], nodes)
        overlay(
            args.docs / f"real_flies_{name}_{vname}{args.tag}.png",
            Path(test["path"]),
            show,
            hv["test"],
            zoom,
        )
    # Head/tail sign of the segment tracks' heading against the GT thorax->head direction.
    g = gts["test"]
    v = g[:, :, nodes.index("head")] - g[:, :, nodes.index("thorax")]
    tt = tracks["test"]
    hd = np.stack(
        [
            tt[tt["agent"] == a].set_index("frame")["heading"].reindex(range(test["n"]))
            for a in SLOTS
        ],
        axis=1,
    )[test["first"] :]
    diff = np.abs(np.angle(np.exp(1j * (np.arctan2(v[..., 1], v[..., 0]) - hd))))
    ok = np.isfinite(diff)
    results.append(
        dict(
            video=name,
            variant="_identity",
            heading=float((diff[ok] < np.pi / 2).mean()),
            **{k: agree[k] for k in agree},
        )
    )


def markdown(results, parts, consist, args, wall) -> str:
    commit = (
        subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
        ).stdout.strip()
        or "uncommitted"
    )
    lines = [
        "## Real fly videos: discovered keypoints against the masks (`benchmarks/real_flies.py`)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch "
        f"thread(s), no GPU; date {datetime.date.today()}; commit {commit}; total wall "
        f"{wall / 60:.0f} min. Budget per learned variant: {args.steps} steps "
        f"({args.epochs} epochs), crops batch {RECIPE['batch_size']} (B-KinD: frames batch "
        f"{BKIND['batch_size']}), seed {args.seed}.",
        "Protocol: first 80% of the frames train, last 20% test; linear regression without bias "
        "from all agents' keypoints (x/W, y/H) to both flies' SLEAP keypoints. The val column, "
        "for choosing settings, uses train frames only: the regression is fitted on the first "
        f"{VAL_FIT:.0%} of them and scored on the rest.",
        f"`bkind_multi` settings: `{json.dumps({**RECIPE, **args.recipe})}`"
        + (f" (changed from the recipe: `{json.dumps(args.recipe)}`)." if args.recipe else "."),
        f"`bkind` settings: `{json.dumps(BKIND)}`.",
        "`untrained`: the `bkind_multi` settings with `lr` 1e-9 (a control: random weights, "
        "BatchNorm statistics calibrated over the same steps).",
        "",
        "| video | variant | %-MSE | mean px error | vs centroids | val %-MSE (train frames) | CPU min (stages run: segment import, discover, heatmaps) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r["variant"] == "_identity":
            continue
        cm = "" if r["cpu_min"] is None else f"{r['cpu_min']:.1f}"
        lines.append(
            f"| {r['video']} | {r['variant']} | {r['pct_mse']:.4f} | {r['px']:.2f} | "
            f"{r['vs_centroid']:+.0f}% | {r['val_pct_mse']:.4f} | {cm} |"
        )
    ident = [r for r in results if r["variant"] == "_identity"]
    lines += [
        "",
        "GT thorax on its assigned mask slot (share of frames): "
        + ", ".join(f"{r['video']} train {r['train']:.3f} / test {r['test']:.3f}" for r in ident),
        "",
        "Segment heading within 90 degrees of the GT thorax->head direction (test frames): "
        + ", ".join(f"{r['video']} {r['heading']:.3f}" for r in ident),
        "",
    ]
    for video in dict.fromkeys(r["video"] for r in results):
        keys = [k for (v, k) in parts if v == video]
        df = pd.DataFrame({k: parts[(video, k)] for k in keys})
        lines += [
            f"### Per-part mean pixel error, {video} (test)",
            "",
            "| part | " + " | ".join(keys) + " |",
            "|---" * (len(keys) + 1) + "|",
        ]
        for part, row in df.iterrows():
            lines.append(f"| {part} | " + " | ".join(f"{x:.1f}" for x in row) + " |")
        lines.append("")
        for (v, k), c in consist.items():
            if v != video:
                continue
            lines += [
                f"### Keypoint consistency, {video}, {k} (test frames)",
                "",
                f"Mean share of frames on the modal node {c['share'].mean():.2f}; "
                f"median body-frame spread {c['spread_px'].median():.1f} px.",
                "",
                "| agent | keypoint | modal nearest GT node | share | median dist px | spread px |",
                "|---|---|---|---|---|---|",
            ]
            for row in c.itertuples():
                lines.append(
                    f"| {row.agent} | {row.keypoint} | {row.node} | {row.share:.2f} | "
                    f"{row.median_px:.1f} | {row.spread_px:.1f} |"
                )
            lines += ["", f"![{video} {k}](../../docs/real_flies_{video}_{k}{args.tag}.png)", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", nargs="+", default=list(VIDEOS), choices=list(VIDEOS))
    ap.add_argument("--only", nargs="*", help="learned variants to run (default: all)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/real_flies"))
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/real_flies.md"))
    ap.add_argument("--steps", type=int, default=600, help="training steps per learned variant")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--set",
        dest="recipe",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change one discover setting of the bkind_multi recipe (YAML value), e.g. isolate=true",
    )
    ap.add_argument(
        "--tag", default="", help="suffix of the work folders and overlay names of this variant"
    )
    args = ap.parse_args()
    recipe = {}
    for item in args.recipe:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set {item!r}: expected KEY=VALUE")
        recipe[key] = yaml.safe_load(value)
    args.recipe = recipe
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    t0 = time.time()
    results, parts, consist = [], {}, {}
    for name in args.videos:
        evaluate_video(name, args, results, parts, consist)
    text = markdown(results, parts, consist, args, time.time() - t0)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(args.out)


if __name__ == "__main__":
    main()
