"""The ``heatmaps`` stage: per-frame, per-agent keypoints with confidence and covariance.

Declaration only (light imports). The stage function is :func:`stages.heatmaps.run.run`; the
model, its preprocessing and the moments of a heatmap (soft-argmax position, confidence,
covariance) belong to the discovery stage (:mod:`stages.discover.inference`,
:mod:`stages.discover.model`, :mod:`stages.discover.geometry`), so training and inference
share one implementation.

Every frame of the video goes through the trained discovery model in batches, gated by the
segment stage's per-agent masks, so agent ``n`` is the same animal in every frame. The table
has one row per frame, agent slot (1..N) and keypoint (0..K-1); with ``masking: none`` (the
single-agent B-KinD baseline) the keypoints belong to the whole frame and ``agent`` is 0:

- ``x``, ``y``: position in pixels of the original frame (pixel centres at integer
  coordinates; resize and padding undone),
- ``confidence``: maximum of the agent's normalised heatmap (1 = all mass on one pixel),
- ``var_x``, ``var_y``, ``cov_xy``: covariance of the normalised heatmap, in original pixels^2,
- ``flags``: a bit field. :data:`FLAG_ABSENT` (value 1): the agent has no keypoints in this
  frame, and its values are NaN (never an invented position). That happens when the agent
  has no mask in the frame, or (then also :data:`FLAG_MASK_TOO_SMALL`, value 2) when its mask
  is so small that it vanishes when the label map is resized to the model's input.

Crops (``input: crop``) are placed from each agent's label map, exactly as in training, so
the tracks table is not read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pyarrow as pa

from pipeline.config import Project, VideoSpec
from pipeline.stage import Artifact, Stage

HEATMAPS_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("frame", pa.int32()),
        ("agent", pa.int16()),
        ("keypoint", pa.int16()),
        ("x", pa.float32()),
        ("y", pa.float32()),
        ("confidence", pa.float32()),
        ("var_x", pa.float32()),
        ("var_y", pa.float32()),
        ("cov_xy", pa.float32()),
        ("flags", pa.int32()),
    ]
)

FLAG_ABSENT = 1
"""``flags`` bit: the agent has no keypoints in this frame (all values NaN)."""

FLAG_MASK_TOO_SMALL = 2
"""``flags`` bit, with :data:`FLAG_ABSENT`: the agent's mask is in the frame but has no pixel
left at the model's input resolution."""


@dataclass(frozen=True)
class HeatmapsConfig:
    """Settings of the ``heatmaps`` stage (the ``stages.heatmaps`` section of a project).

    Parameters
    ----------
    batch_size
        Frames per forward pass. Memory use is bounded by this, not by the video's length.
    prefetch
        Batches decoded ahead by a background thread (video frames and label maps), so decoding
        overlaps the model; 0 decodes in the main thread between forward passes. The table is
        the same either way.
    precision
        ``auto``: bf16 autocast on a GPU that supports it, fp32 otherwise (always fp32 on a
        CPU); ``fp32``; ``bf16`` (on a GPU; a CPU runs fp32). The soft-argmax, confidence and
        covariance are always computed in fp32; only the network runs in bf16.
    channels_last
        Use the channels_last memory format on CUDA (faster convolutions on tensor cores).
    compile
        Compile the keypoint network with ``torch.compile`` (pays a compile time once per run
        and input shape; worth it on long videos on a GPU).
    """

    batch_size: int = 16
    prefetch: int = 2
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    channels_last: bool = True
    compile: bool = False

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.prefetch < 0:
            raise ValueError(f"prefetch: must be >= 0, got {self.prefetch}")


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    return [video.path]


STAGE = Stage(
    name="heatmaps",
    upstream=("segment", "discover"),
    per_video=True,
    config=HeatmapsConfig,
    artifacts=(Artifact("", HEATMAPS_SCHEMA),),
    run="stages.heatmaps.run:run",
    # The discover stage's code that heatmaps runs (loading and applying the model, its
    # preprocessing and geometry) decides the coordinates too.
    code=(
        "stages.heatmaps",
        "stages.discover.inference",
        "stages.discover.geometry",
        "stages.discover.checkpoint",
        "stages.discover.model",
    ),
    inputs=_inputs,
    description="keypoints, confidence and covariance for every frame, from the trained model",
)
