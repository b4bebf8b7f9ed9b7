"""The ``features`` stage: generic per-frame behaviour features from keypoints.

Declaration only (light imports); the numerical work is in :mod:`stages.features.compute`
and the stage function, which reads the inputs and writes the table, in
:mod:`stages.features.run`.

One row per frame of the video, in frame order: ``video_id``, ``frame`` and one ``float32``
column per feature. Agents are numbered by their segment slot (``a1`` .. ``aN``, the same
animal in every frame); keypoints by their index, from 0, zero-padded to two digits
(``kp00`` .. ``kp09``; three digits from 100 keypoints on). Column names:

=================================  ============================================================
``a1_kp03_x``, ``a1_kp03_y``       position in pixels of the original frame (``positions``)
``a1_kp03_speed``                  speed in pixels/s (``speed``)
``a1_kp03_accel``                  magnitude of the acceleration vector in pixels/s^2 (``speed``)
``dist_a1kp00_a2kp05``             distance in pixels between two keypoints, every pair within
                                   and across agents (``distances``)
``a1_axis_sin``, ``a1_axis_cos``   direction of agent 1's body axis against the image x axis
                                   (image y points down) (``angles``)
``a1_kp00_kp01_sin``/``_cos``      direction from keypoint 0 to keypoint 1 of agent 1 against
                                   the image x axis (``angles``)
``a1_kp00_kp01_rel_a2_sin``/...    the same direction relative to the direction from agent 1's
                                   keypoint centroid to agent 2's (``angles``)
``a1_bearing_a2_sin``/``_cos``     direction from agent 1 to agent 2 relative to agent 1's body
                                   axis: where agent 2 is, seen by agent 1 (``angles``)
``a1_a2_heading_sin``/``_cos``     agent 2's body axis relative to agent 1's (``angles``)
``a1_kp03_conf``                   heatmap maximum (``include_confidence``)
``a1_kp03_var_x``/``var_y``/       covariance of the normalised heatmap, pixels^2
``cov_xy``                         (``include_covariance``)
``mask_a1_area``                   mask area in pixels, from the segment tracks (``mask_features``)
``mask_a1_speed``                  mask centroid speed in pixels/s
``mask_a1_elongation``             minor / major ellipse axis of the mask (1 = round)
``mask_dist_a1_a2``                distance between the mask centroids
``mask_heading_a1_a2_sin2``/       relative orientation of the two mask ellipses, as sin and cos
``cos2``                           of twice the angle (an ellipse axis has no front and back)
``a1_interp_flag``                 1 where a gap of agent 1 (any keypoint) was interpolated
``a1_gap_flag``                    1 where agent 1 (any keypoint) is still missing: a gap longer
                                   than ``max_gap`` or at the start or end of the video, whose
                                   features are NaN
=================================  ============================================================

Speeds and accelerations are central differences (second-order one-sided ones in the first
and last frame), so a frame next to a missing one has NaN speed, and one up to two frames away NaN
acceleration; smoothing averages only observed values and never fills a gap.

The body axis is the first principal axis of an agent's keypoints. An axis has no
direction by itself, so it is oriented consistently in time (each frame's axis is flipped to
agree with the previous frame's) and each run of frames without a gap is pointed towards
keypoint 0 on average. A discovered keypoint is the same body part in every frame, so the
axis keeps pointing to the same end of the animal.

With ``source: gt`` the keypoints come from the video's ``keypoints_gt`` table instead of the
``heatmaps`` stage. Agents are mapped to slots 1..N in sorted order of their ids (numeric
order when every id is an integer or an integer-valued string, text order otherwise) and
keypoint names to indices 0..K-1 in sorted text order; the mapping is recorded in the
manifest's ``info``. The table must have exactly the project's number of agents. Rows with
NaN coordinates count as missing; the optional ``visible`` column is not used (an occluded
ground-truth keypoint still has a true position). Ground truth has no confidence or
covariance, so those columns are left out (with a warning) under ``source: gt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.stage import Artifact, Stage

FEATURES_SCHEMA = pa.schema([("video_id", pa.string()), ("frame", pa.int32())])


@dataclass(frozen=True)
class FeaturesConfig:
    """Settings of the ``features`` stage (the ``stages.features`` section of a project).

    Parameters
    ----------
    source
        ``discovered``: keypoints from the ``heatmaps`` stage; ``gt``: the video's
        ``keypoints_gt`` table, so a classifier can be compared on ground truth with
        everything else equal.
    smoothing
        Window, in frames, of a centred moving average applied to the positions before any
        feature is computed; 0 (or 1) switches it off; otherwise an odd number.
    max_gap
        Longest run of missing frames (per agent and keypoint) that is filled by linear
        interpolation; longer runs, and runs at the start or end, stay NaN and are flagged.
    positions
        Include the keypoint positions themselves.
    speed
        Include per-keypoint speed and acceleration.
    distances
        Include the distance between every pair of keypoints, within and across agents.
    angles
        Include body-axis and keypoint-pair directions, absolute and relative to the other agents.
    include_confidence
        Include each keypoint's confidence (``source: discovered`` only).
    include_covariance
        Include each keypoint's heatmap covariance (``source: discovered`` only).
    mask_features
        Include the mask features (area, centroid speed and distance, relative orientation)
        from the segment stage's tracks.
    inputs
        ``switches`` (the default): the switches above decide. The other values are the
        paper's classifier inputs and replace the switches: ``pose``, the keypoint
        coordinates only (``a1_kp03_x``, ``a1_kp03_y``); ``pose_conf``, those and each
        keypoint's confidence; ``pose_conf_cov``, those and its covariance too. The per-agent
        ``interp_flag`` / ``gap_flag`` columns, which say where coordinates were filled in or
        are missing, come with every choice.
    """

    source: Literal["discovered", "gt"] = "discovered"
    smoothing: int = 0
    max_gap: int = 5
    positions: bool = True
    speed: bool = True
    distances: bool = True
    angles: bool = True
    include_confidence: bool = False
    include_covariance: bool = False
    mask_features: bool = True
    inputs: Literal["switches", "pose", "pose_conf", "pose_conf_cov"] = "switches"

    def __post_init__(self) -> None:
        # An input preset sets the switches once, so the parameter hash and every reader
        # see the columns that are computed.
        if self.inputs != "switches":
            preset = {
                "positions": True,
                "speed": False,
                "distances": False,
                "angles": False,
                "include_confidence": self.inputs in ("pose_conf", "pose_conf_cov"),
                "include_covariance": self.inputs == "pose_conf_cov",
                "mask_features": False,
            }
            for name, value in preset.items():
                object.__setattr__(self, name, value)

    def validate(self) -> None:
        if self.smoothing < 0 or (self.smoothing > 1 and self.smoothing % 2 == 0):
            raise ValueError(
                f"smoothing: must be 0 (off) or an odd window length in frames, got {self.smoothing}"
            )
        if self.max_gap < 0:
            raise ValueError(f"max_gap: must be >= 0 frames, got {self.max_gap}")


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    # The video is read for its frame rate; the ground truth only when it is the source.
    # The section was validated when the project was loaded, so the raw value is safe.
    paths = [video.path]
    source = (project.stages.get("features") or {}).get("source", "discovered")
    if source == "gt" and video.keypoints_gt is not None:
        paths.append(video.keypoints_gt)
    return paths


STAGE = Stage(
    name="features",
    upstream=("heatmaps", "segment"),
    per_video=True,
    config=FeaturesConfig,
    artifacts=(Artifact("", FEATURES_SCHEMA, extra_columns=pa.float32()),),
    run="stages.features.run:run",
    code=("stages.features", "pipeline.keypoints_gt"),
    inputs=_inputs,
    # Features of ground-truth keypoints need no discovered keypoints.
    needs=lambda c, p: ("segment",) if c.source == "gt" else ("heatmaps", "segment"),
    description="speed, acceleration, distances and angles per frame, from keypoints",
)
