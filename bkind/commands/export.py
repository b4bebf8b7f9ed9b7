"""Export a project's discovered keypoints (the heatmaps stage) for the pose ecosystem.

  bkind export PROJECT.yaml --format dlc-h5|dlc-csv|sleap-h5|video --out DIR [--video ID]

Per video: DIR/<id>.dlc.h5 or DIR/<id>.dlc.csv (DeepLabCut: scorer / individuals / bodyparts /
coords columns), DIR/<id>.analysis.h5 (SLEAP analysis HDF5, the layout SLEAP writes), or
DIR/<id>.overlay.mp4 (the video with each agent's keypoints in its own colour). These open in
DeepLabCut, SLEAP, movement, SimBA and keypoint-moseq. Agents are named agent1..agentN (agent0:
the whole frame, under masking: none) and keypoints kp0..kpK-1.

Frames are numbered as in the video file: a video that is a frame range of its file
(``frames: [start, stop]``, e.g. the parts of ``bkind import ... --test-fraction``) has its
keypoints at rows ``start..stop-1`` and NaN before, so that they land on the right frame of the
file that ``video_path`` names. The overlay video shows the range only.

The likelihood (DeepLabCut) and point score (SLEAP) is
:func:`pipeline.formats.pose.export_likelihood`: the chance that the keypoint lies within a tenth
of a body length of the reported point, from the heatmap's spread; 0.6 and above (the
ecosystem's usual threshold) is what bkind-multi calls confident. The heatmaps table keeps the
raw softmax peak as ``confidence``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)

FORMATS = {
    "dlc-h5": ".dlc.h5",
    "dlc-csv": ".dlc.csv",
    "sleap-h5": ".analysis.h5",
    "video": ".overlay.mp4",
}
HEATMAPS = "heatmaps"
SEGMENT = "segment"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")
    parser.add_argument("--format", required=True, choices=list(FORMATS), help="output format")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder for the exported files")
    parser.add_argument("--video", metavar="ID", help="only this video")


def export_video(project, video, fmt: str, out_dir: Path, stages=None) -> Path:
    """Export the heatmaps table of one video of ``project`` in format ``fmt``; return the file.

    Parameters
    ----------
    project
        The loaded :class:`~pipeline.config.Project`.
    video
        One of its :class:`~pipeline.config.VideoSpec`.
    fmt
        A key of :data:`FORMATS`.
    out_dir
        Folder for the file (created if needed).
    stages
        Stage declarations (default: the product's): ``heatmaps`` locates the table, ``segment``
        the tracks that give the body length of the likelihood.
    """
    from bkind.project import Runner
    from pipeline.formats.pose import Pose, export_likelihood, pose_from_table
    from pipeline.runner import RunError
    from pipeline.store import read_table

    runner = Runner(project, stages)
    if HEATMAPS not in runner.stages:
        raise RunError(f"{project.path}: this installation has no {HEATMAPS!r} stage to export")
    stage = runner.stages[HEATMAPS]
    state = runner.status(stage, video.id)
    if state.state == "missing":
        raise RunError(
            f"{project.path}: video {video.id!r} has no keypoints yet; run "
            f"`bkind run {project.path.name} --until {HEATMAPS}` first"
        )
    if state.state != "fresh":
        log.warning(
            "%s: exporting %s keypoints of %s (%s)",
            project.path.name,
            state.state,
            video.id,
            state.label,
        )
    artifact = stage.artifact("")
    table = read_table(project.workdir / stage.name / artifact.file_name(video.id), artifact.spec)
    out = Path(out_dir) / f"{video.id}{FORMATS[fmt]}"
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "video":
        from pipeline.formats.overlay_video import write_overlay

        # The overlay is drawn on the video's own frames (the range), numbered from 0.
        return write_overlay(video.source, pose_from_table(table, video.id), out, fps=video.fps)
    df = table.to_pandas()
    length = body_length(runner, video)
    df["likelihood"] = export_likelihood(df["var_x"], df["var_y"], df["cov_xy"], length)
    pose = pose_from_table(df, video.id, score="likelihood")
    # Rows are frames of the file that video_path names, not of the range.
    start = video.frames[0] if video.frames is not None else 0
    pose = Pose(pose.xy, pose.keypoint_names, pose.agent_names, pose.frames + start, pose.scores)
    if fmt in ("dlc-h5", "dlc-csv"):
        from pipeline.formats.dlc import write_dlc

        return write_dlc(out, pose)
    if fmt == "sleap-h5":
        from pipeline.formats.sleap import write_analysis_h5

    return write_analysis_h5(out, pose, video_path=str(video.path), labels_path=str(project.path))


def body_length(runner, video) -> float:
    """The animals' body length in ``video`` (pixels): the median mask major axis of its tracks.

    It sets the scale of the exported likelihood (:func:`pipeline.formats.pose.export_likelihood`).
    """
    import numpy as np

    from pipeline.runner import RunError
    from pipeline.store import read_table

    project = runner.project
    if SEGMENT not in runner.stages:
        raise RunError(f"{project.path}: the likelihood of an export needs the {SEGMENT!r} stage")
    stage = runner.stages[SEGMENT]
    path = project.workdir / stage.name / stage.artifact("tracks").file_name(video.id)
    major = read_table(path).column("major").to_numpy(zero_copy_only=False)
    major = major[np.isfinite(major) & (major > 0)]
    if major.size == 0:
        raise RunError(f"{path}: no animal was found in video {video.id!r}, so no body length")
    return float(np.median(major))


def run(args: argparse.Namespace) -> int:
    from bkind.project import load_project

    project = load_project(args.project)
    videos = [project.video(args.video)] if args.video else list(project.videos)
    for v in videos:
        path = export_video(project, v, args.format, Path(args.out))
        print(f"{v.id}: {path}")
    return 0
