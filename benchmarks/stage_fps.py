"""Frames per second of every per-video stage at its defaults, against each video's own fps.

Issue 21 ("Inference at video speed"): does each per-video stage keep up with the camera? For
each video the benchmark times, from the stage manifests (the runner's wall ``seconds`` of
each per-video unit), the stages ``segment``, ``heatmaps``, ``features`` and, where there are
behaviour labels to train a classifier on, ``predict``, every one at its default settings.
Frames per second = frames of the video / the unit's wall seconds. Each video's decode-only
rate (every frame read with the tool's own reader, :func:`pipeline.video.iter_frames`) is
measured in the same run, before and after its stages, so the figures can be read as ratios
on a noisy machine.

Videos:

* the two shared fly videos (``fly_pair_3000.mp4``, 25 fps; ``centered_pair_low_quality.mp4``,
  15 fps; see :mod:`benchmarks.shared_data`), one project each (the video is its train split).
  They have no behaviour labels: segment, heatmaps and features only;
* a synthetic world of two same-look mice (:mod:`evaluation.synth`, 30 fps): one train and
  one test video of ``--synth-frames`` frames at ``--size`` px, with labels, so classify
  (training, reported apart) and predict run too.

heatmaps and predict need a trained model. Their speed does not depend on how well it was
trained, so the training stages run at a small budget (:data:`TRAINING`: discover
``steps: 20``, classify ``epochs: 3`` of its 15; ``--steps`` and ``--classify-epochs`` change
them); every other setting of every stage, the model shapes (and classify's five seeds)
included, is the default.

Usage::

    nice -n 10 .venv/bin/python benchmarks/stage_fps.py [--frames N] [--no-flies]

``--frames N`` cuts every video to its first N frames (a quick check). Writes the projects
under ``--workdir`` (default ``runs/stage_fps``, git-ignored) and the tables to ``--out``
(default ``benchmarks/results/stage_fps.md``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import cpu_name  # noqa: E402

#: The per-video stages timed (in pipeline order); predict only where labels train a classifier.
INFERENCE = ("segment", "heatmaps", "features", "predict")

#: The settings that are not the defaults: the training budgets, nothing else.
TRAINING: dict[str, dict] = {
    "discover": {"steps": 20},
    "classify": {"epochs": 3},
}

FLY_VIDEOS = ("fly_pair_3000.mp4", "centered_pair_low_quality.mp4")


def decode_seconds(source) -> tuple[int, float]:
    """Frames of ``source`` (a path or :class:`pipeline.video.Clip`) and seconds to read them all."""
    from pipeline.video import iter_frames

    t = time.perf_counter()
    n = sum(1 for _ in iter_frames(source))
    return n, time.perf_counter() - t


def run_project(path: Path, until: str) -> list[dict]:
    """Run the project's stages up to ``until``; the new manifests (every unit afresh)."""
    from bkind.project import Runner, load_project

    return Runner(load_project(path)).run(until=until, force=True)


def fly_project(work: Path, video: Path, frames: int | None, stages: dict) -> Path:
    """A one-video project of a shared fly video (its train split), first ``frames`` frames."""
    from pipeline.project_file import project_document, video_entry, write_project_file

    folder = work / video.stem
    entry = video_entry(
        folder, video.stem, video, "train", frames=None if frames is None else (0, frames)
    )
    doc = project_document(2, [entry], workdir="work", device="cpu", stages=stages)
    return write_project_file(folder / "project.yaml", doc)


def synth_project(work: Path, frames: int, size: int, stages: dict) -> Path:
    """The synthetic two-mouse world (one train, one test video), written once per size."""
    from evaluation.synth import SynthConfig, make_dataset
    from pipeline.project_file import write_project_file

    folder = work / f"synth_{frames}_{size}"
    base = folder / "project.yaml"
    if not (folder / "synth.done").is_file():
        cfg = SynthConfig(frames=frames, videos=2, test_videos=1, width=size, height=size)
        make_dataset(folder, cfg)
        (folder / "synth.done").write_text("ok\n")
    data = yaml.safe_load(base.read_text())
    data.update(workdir="work", device="cpu", stages=stages)
    return write_project_file(folder / "bench.yaml", data)


def measure(path: Path, until: str) -> tuple[list[dict], dict[str, dict]]:
    """Run one project; its manifests and, per video, frames, fps and the two decode passes."""
    from bkind.project import load_project
    from pipeline.video import probe

    project = load_project(path)
    videos = {}
    for v in project.videos:
        source = v.source
        n, before = decode_seconds(source)
        fps = v.fps if v.fps else probe(v.path).fps
        videos[v.id] = {"source": source, "frames": n, "fps": fps, "decode": [before]}
    manifests = run_project(path, until)
    for info in videos.values():
        info["decode"].append(decode_seconds(info["source"])[1])
    return manifests, videos


def rows(
    name: str, manifests: list[dict], videos: dict[str, dict], budget: dict
) -> tuple[list, list]:
    """Table rows: one per video and inference stage (and decode-only), one per training stage."""
    inference, training = [], []
    for vid, info in videos.items():
        n, fps = info["frames"], info["fps"]
        decode_fps = [n / s for s in info["decode"]]
        ref = sum(decode_fps) / len(decode_fps)
        inference.append(
            {
                "video": vid,
                "frames": n,
                "video_fps": fps,
                "stage": "decode only",
                "seconds": sum(info["decode"]) / len(info["decode"]),
                "fps": ref,
                "decode_fps": decode_fps,
                "ratio": 1.0,
            }
        )
        for stage in INFERENCE:
            found = [m for m in manifests if m["stage"] == stage and m["video"] == vid]
            if not found:
                continue
            s = float(found[0]["seconds"])
            inference.append(
                {
                    "video": vid,
                    "frames": n,
                    "video_fps": fps,
                    "stage": stage,
                    "seconds": s,
                    "fps": n / s,
                    "ratio": n / s / ref,
                }
            )
    for m in manifests:
        if m["video"] is None and m["stage"] in budget:
            training.append({"project": name, "stage": m["stage"], "seconds": float(m["seconds"])})
    return inference, training


def settings(section: dict) -> str:
    """A stage section as inline code (``defaults`` when empty)."""
    return ", ".join(f"`{k}: {v}`" for k, v in section.items()) or "defaults"


def settings_note(stage: str, budget: dict) -> str:
    """What the settings column says of an inference stage."""
    if stage == "decode only":
        return "`iter_frames`, RGB"
    if stage == "heatmaps":
        return f"defaults (its model trained at discover {settings(budget['discover'])})"
    if stage == "predict":
        return f"defaults (its classifiers trained at classify {settings(budget['classify'])})"
    return "defaults"


def tables(inference: list[dict], training: list[dict], budget: dict) -> str:
    """The markdown tables of the measured rows."""
    lines = [
        "| video | frames | video fps | stage | settings | wall s | frames/s | x real time "
        "| / decode-only |",
        "|---|---:|---:|---|---|---:|---:|---:|---:|",
    ]
    for r in inference:
        fps = f"{r['fps']:.0f}" if r["fps"] >= 100 else f"{r['fps']:.1f}"
        if "decode_fps" in r:
            fps += " (" + " / ".join(f"{x:.0f}" for x in r["decode_fps"]) + ")"
        lines.append(
            f"| {r['video']} | {r['frames']} | {r['video_fps']:g} | {r['stage']} "
            f"| {settings_note(r['stage'], budget)} | {r['seconds']:.1f} | {fps} "
            f"| {r['fps'] / r['video_fps']:.2f} | {r['ratio']:.3f} |"
        )
    lines += [
        "",
        "| project | training stage | settings | wall s |",
        "|---|---|---|---:|",
    ]
    for r in training:
        section = budget[r["stage"]]
        what = f"{settings(section)} (not default), rest default" if section else "defaults"
        lines.append(f"| {r['project']} | {r['stage']} | {what} | {r['seconds']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from benchmarks.shared_data import flies

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=0, help="cut every video to N frames (0: all)")
    ap.add_argument("--synth-frames", type=int, default=1800, help="frames per synthetic video")
    ap.add_argument("--size", type=int, default=320, help="synthetic frame side in px")
    ap.add_argument("--steps", type=int, default=TRAINING["discover"]["steps"])
    ap.add_argument("--classify-epochs", type=int, default=None, help="classify epochs (default 3)")
    ap.add_argument("--no-flies", action="store_true", help="only the synthetic world")
    ap.add_argument("--data", type=Path, default=None, help="folder of the fly videos")
    ap.add_argument("--workdir", type=Path, default=ROOT / "runs" / "stage_fps")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "stage_fps.md")
    args = ap.parse_args(argv)
    budget = {k: dict(v) for k, v in TRAINING.items()}
    budget["discover"]["steps"] = args.steps
    if args.classify_epochs is not None:
        budget["classify"]["epochs"] = args.classify_epochs
    frames = args.frames or None
    load = [os.getloadavg()[0]]
    inference, training = [], []
    if not args.no_flies:
        data = args.data or flies()
        for name in FLY_VIDEOS:
            path = fly_project(args.workdir, data / name, frames, {"discover": budget["discover"]})
            manifests, videos = measure(path, "features")
            a, b = rows(Path(name).stem, manifests, videos, budget)
            inference += a
            training += b
            print(tables(a, b, budget), flush=True)
            load.append(os.getloadavg()[0])
    n = min(frames, args.synth_frames) if frames else args.synth_frames
    path = synth_project(args.workdir, n, args.size, budget)
    manifests, videos = measure(path, "predict")
    a, b = rows(f"synthetic mice {args.size}px", manifests, videos, budget)
    inference += a
    training += b
    load.append(os.getloadavg()[0])
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    header = (
        f"Per-video stages at their defaults, commit {commit}, "
        f"{datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; {cpu_name()}, {os.cpu_count()} cores, "
        f"device cpu; 1-minute load average {min(load):.1f}-{max(load):.1f} (sampled "
        f"{len(load)} times); frames/s = frames / the stage's wall seconds for that video "
        "(its manifest); x real time = frames/s / the video's fps; decode-only: mean of a "
        "pass before and one after the video's stages (each in brackets).\n"
    )
    text = header + "\n" + tables(inference, training, budget)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
