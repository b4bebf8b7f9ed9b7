"""Segment ingest: one mask and one stable identity per agent and frame.

``method: background`` (the default) segments the video itself on the CPU with no weights
(background subtraction, blob splitting, Hungarian identity tracking; see
:mod:`stages.segment.background` and :mod:`stages.segment.tracking`). The other methods import
masks made by other tools (:mod:`stages.segment.importers`): ``deva``, ``sam2``, ``coco-rle``
and ``label-png``; their ids are mapped onto stable agent slots 1..N.

Outputs per video (see :data:`TRACKS_SCHEMA`, :data:`evaluation.mask_quality.QUALITY_SCHEMA` and
:data:`pipeline.masks.MASKS_SCHEMA`):

``<video>.masks.parquet``
    One row per frame, a lossless PNG label map (0 background, n = agent slot n).
``<video>.tracks.parquet``
    One row per frame and agent slot 1..N, including frames in which the agent was not
    found: such a row has ``area = 0``, bounding box ``-1``, NaN centroid, ellipse and heading,
    ``score = 0`` and the :data:`ABSENT` flag (and that slot is missing from the label map).
    The bounding box is ``x0 <= x < x1``, ``y0 <= y < y1`` (``mask[y0:y1, x0:x1]``); the
    centroid is in pixels of the original frame; ``angle`` is the orientation of the major
    axis of the moment ellipse in radians, in (-pi/2, pi/2], measured from the +x axis
    towards +y (image rows go down); ``major`` and ``minor`` are full axis lengths
    (4 sqrt(eigenvalue) of the pixel covariance, as in regionprops). ``heading`` is the
    direction the animal faces, in radians in [-pi, pi), from +x towards +y like ``angle``:
    the axis of the body core (the mask's strong-contrast pixels, ``heading_axis``) or of the
    mask, the sign resolved from the *motion* (the axis is unwrapped over
    each run of frames where the agent is present, and each run takes the sign that most of its
    faster frames move along; see :mod:`stages.segment.heading`), so an animal walking
    backwards for a whole run is given the opposite heading. ``score`` is
    ``exp(-cost)`` of the identity assignment for ``method: background`` (1 = the detection
    continues the agent perfectly) and the source's score for imports (1.0 when it has none).
``<video>.quality.parquet``
    How the masks went (:mod:`stages.segment.quality`): per agent slot, the share of frames it
    was found, merged, uncertain, relinked, its longest motionless run, how often it sat still
    while something moved where no agent was tracked (a ghost), and its mask-area drift. When
    these look wrong the stage logs a one-line warning, which the manifest keeps (``info.warning``)
    and ``bkind status`` shows.
``<video>.sheet.png`` (``method: background``)
    A contact sheet: four evenly spaced frames and the six worst (agents not found, uncertain,
    merged) with each agent's mask outline and id.

Flag bits of ``tracks.flags`` (an ``int32`` bit field):

==========  =====  ============================================================
name        value  meaning
==========  =====  ============================================================
ABSENT      1      the agent was not found in this frame (no mask)
MERGED      2      the agent shared one foreground blob with other agents; its mask is
                   a split of that blob (seeded watershed, or a shape fallback)
FRAGMENTED  4      the agent's mask joins several separate blobs
UNCERTAIN   8      the identity is doubtful: the assignment was ambiguous, outside the
                   motion gate, or the merged blob was split without seeds; or the
                   agents shared a blob and no cue (appearance, motion, stillness) checked
                   their slots when they parted (the relinker keeps them and flags the
                   episode)
RELINKED    16     identities were permuted here by the post-crossing relinker
OVERLAP     32     imported masks overlapped; contested pixels went to one agent
==========  =====  ============================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pyarrow as pa

from evaluation.mask_quality import QUALITY_SCHEMA
from pipeline.config import Project, VideoSpec, config_from_dict
from pipeline.masks import MASKS_SCHEMA
from pipeline.stage import Artifact, Stage
from stages.segment.importers import IMPORTERS

ABSENT = 1
MERGED = 2
FRAGMENTED = 4
UNCERTAIN = 8
RELINKED = 16
OVERLAP = 32

FLAGS = {
    "absent": ABSENT,
    "merged": MERGED,
    "fragmented": FRAGMENTED,
    "uncertain": UNCERTAIN,
    "relinked": RELINKED,
    "overlap": OVERLAP,
}

TRACKS_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("frame", pa.int32()),
        ("agent", pa.int16()),
        ("area", pa.int32()),
        ("x0", pa.int32()),
        ("y0", pa.int32()),
        ("x1", pa.int32()),
        ("y1", pa.int32()),
        ("cx", pa.float32()),
        ("cy", pa.float32()),
        ("angle", pa.float32()),
        ("major", pa.float32()),
        ("minor", pa.float32()),
        ("heading", pa.float32()),
        ("score", pa.float32()),
        ("flags", pa.int32()),
    ]
)

METHODS = ("background", *IMPORTERS)


@dataclass(frozen=True)
class SegmentConfig:
    """Settings of the segment stage (``stages: segment:`` in the project file).

    Attributes
    ----------
    method
        ``background`` segments the video (CPU, no weights); ``deva``, ``sam2``,
        ``coco-rle`` and ``label-png`` import masks made elsewhere.
    source
        Importers: where the masks of a video are, as a path template with ``{video}``
        (the video id), relative to the project file's folder. ``deva``: a DEVA output folder
        (``Annotations/*.png``, optional ``pred.json``); ``sam2``: a folder of palette PNGs,
        or a folder with one sub-folder of binary PNGs per object; ``coco-rle``: a COCO /
        YouTube-VIS RLE JSON file or a MOTS ``.txt`` file; ``label-png``: a folder of
        label-map PNGs. Default per method: ``deva/{video}``, ``sam2/{video}``,
        ``masks/{video}.json``, ``labels/{video}``.
    first_index
        Importers: the frame number in the file names (or ``image_id`` / MOTS frame) that
        is the video's frame 0.
    categories
        Importers: keep only objects of these category ids (empty: all).
    agents_mode
        ``fixed``: every frame has the project's ``agents`` agents (missing ones are flagged
        absent and re-acquired); ``variable``: up to ``agents`` agents, with births and
        deaths.
    background
        ``median`` of frames sampled across the video, or ``mog2`` (OpenCV's adaptive
        mixture model, for drifting light; animals that stop for long fade into it).
    background_frames
        Frames sampled for the median, the threshold and the typical animal area.
    background_scope
        Where those frames are sampled for a video that is a frame range of its file
        (``frames:`` in the project): ``file``, across the whole file (the same camera and
        arena; a short range in which the animals hardly move would otherwise leave them in
        its median), or ``video``, within the range only (e.g. when the rest of the file is
        lit or framed differently).
    heading_context
        For a video that is a frame range of its file: up to this many frames of the file
        before and after the range are segmented and tracked too, then dropped, so that the
        head/tail sign of a range is voted on the whole of each run of motion it belongs to
        (animals that court or turn in a short range can move backwards for all of it).
        0: the range alone.
    polarity
        ``light-on-dark`` (animals brighter than the background), ``dark-on-light``,
        ``both`` (animals of both kinds, such as CalMS21's black and white mice: the absolute
        difference from the background), or ``auto`` (the sign of the sampled frames'
        stronger difference from the background; ``auto`` never picks ``both``).
    threshold
        Foreground threshold on the background difference (grey levels); ``None``: Otsu on
        the sampled frames (at least 4 noise standard deviations).
    low_threshold
        Hysteresis: pixels above this contrast join a blob when connected to pixels above
        ``threshold`` (tails, legs, wings); ``None``: max(2.5 noise SD, 0.3 threshold).
    edge_fraction
        Peel a blob's outer pixel ring where the contrast is below this fraction of the
        largest contrast within 2 px (the blur halo of bold edges); 0 disables.
    fill_holes
        Fill holes inside blobs (animals are solid from above).
    gain_compensation
        Scale the background by each frame's global brightness (flicker, lighting drift).
    open_radius, close_radius
        Radii (pixels) of the morphological opening (removes specks) and closing (fills
        holes, joins legs to bodies); 0 disables.
    roi
        Region of interest ``[x0, y0, x1, y1]`` in pixels; outside it nothing is foreground.
    roi_mask
        Path (relative to the project file) of an image whose non-zero pixels are the
        region of interest, e.g. a circular arena.
    animal_area
        Area (pixels) of one animal; ``None``: learned from the sampled frames.
    min_area_fraction
        Blobs smaller than this fraction of the animal area are noise.
    split
        How a blob shared by several agents is divided: ``gmm`` (EM on a Gaussian mixture
        of its pixels, started from the agents' predicted positions, each keeping its size)
        or ``watershed`` (seeded with the agents' predicted masks, following intensity edges).
    split_thin
        ``gmm`` only: parts of a shared blob thinner than this fraction of an animal length
        (tails, legs, a wing edge: what an opening of that radius removes) are left out of
        the mixture fit and then join the body they grow from, so that a tail lying far
        from its body's centre does not pull the boundary; 0 (the default) fits every
        pixel. 0.08 helped synthetic tailed mice (IDF1 0.923 -> 0.955) but hurt the shared
        fly videos, whose wings it cuts off (centered_pair mask-centroid %-MSE 0.075 ->
        0.083), so it is opt-in.
    max_speed
        Motion gate: a detection farther than ``max_speed`` animal lengths (sqrt of the
        area) per frame from an agent's predicted position cannot continue that agent.
    weight_distance, weight_iou, weight_area
        Weights of the assignment cost: predicted-centroid distance (in animal lengths),
        1 - IoU with the agent's previous mask, and |log area ratio|.
    max_missing
        ``variable`` mode: frames after which an unseen agent's slot is freed for births.
    relink
        Re-check identities after agents separate (appearance and motion cues), swapping
        them when the evidence clearly favours it.
    relink_margin
        How much lower (in cost units, roughly standard deviations) the swapped assignment's
        cost must be for the relinker to swap.
    heading_axis
        The axis the ``heading`` is resolved on: ``core``, the ellipse of the mask's body core
        (pixels above ``threshold`` for ``background``; the Otsu-brighter or -darker half of
        the mask's pixels in the frame for imports, which then read the video), falling back
        to the mask when the core is under a fifth of it; ``mask``, the mask's own ellipse.
        Grown masks with spread wings or legs are often nearly round, which flips head and
        tail; the core is not (see :mod:`stages.segment.measure`).
    frame_count_check
        ``error``: a video that decodes fewer frames than its container reports is an error;
        ``warn``: log it and use the frames that decode.
    tracking
        ``method: background`` only. ``false``: segment every frame on its own and number
        the agents of each frame by position, with no tracker, relinker or heading vote (the
        paper's per-frame segmentation row; identities swap, and ``heading`` has no head/tail
        sign; see :mod:`stages.segment.framewise`).
    """

    method: Literal[METHODS] = "background"
    source: str | None = None
    first_index: int = 0
    categories: list[int] = field(default_factory=list)
    agents_mode: Literal["fixed", "variable"] = "fixed"
    background: Literal["median", "mog2"] = "median"
    background_frames: int = 24
    background_scope: Literal["file", "video"] = "file"
    heading_context: int = 1000
    polarity: Literal["auto", "light-on-dark", "dark-on-light", "both"] = "auto"
    threshold: float | None = None
    low_threshold: float | None = None
    edge_fraction: float = 0.5
    fill_holes: bool = True
    gain_compensation: bool = True
    open_radius: int = 1
    close_radius: int = 1
    roi: list[int] | None = None
    roi_mask: str | None = None
    animal_area: int | None = None
    min_area_fraction: float = 0.2
    split: Literal["gmm", "watershed"] = "gmm"
    split_thin: float = 0.0
    max_speed: float = 1.5
    weight_distance: float = 1.0
    weight_iou: float = 1.0
    weight_area: float = 0.5
    max_missing: int = 25
    relink: bool = True
    relink_margin: float = 2.0
    heading_axis: Literal["core", "mask"] = "core"
    frame_count_check: Literal["error", "warn"] = "error"
    tracking: bool = True

    def validate(self) -> None:
        """Check value ranges (called by :func:`pipeline.config.config_from_dict`)."""
        if not self.tracking and self.method != "background":
            raise ValueError("tracking: false is for method background (imports keep their ids)")
        if self.method == "background" and self.source is not None:
            raise ValueError(f"source: only for the importers ({', '.join(IMPORTERS)})")
        if self.source is not None and not self.source.strip():
            raise ValueError("source: must not be empty")
        if self.heading_context < 0:
            raise ValueError(f"heading_context: must be >= 0, got {self.heading_context}")
        if self.background_frames < 3:
            raise ValueError(f"background_frames: need at least 3, got {self.background_frames}")
        for name in ("threshold", "low_threshold"):
            value = getattr(self, name)
            if value is not None and not 0 < value < 255:
                raise ValueError(f"{name}: must be in (0, 255), got {value}")
        if (
            self.threshold is not None
            and self.low_threshold is not None
            and self.low_threshold > self.threshold
        ):
            raise ValueError(
                f"low_threshold ({self.low_threshold}) must not exceed threshold ({self.threshold})"
            )
        for name in ("open_radius", "close_radius", "first_index", "max_missing"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.roi is not None:
            if len(self.roi) != 4:
                raise ValueError(f"roi: expected [x0, y0, x1, y1], got {self.roi}")
            x0, y0, x1, y1 = self.roi
            if x0 < 0 or y0 < 0 or x1 <= x0 or y1 <= y0:
                raise ValueError(f"roi: need 0 <= x0 < x1 and 0 <= y0 < y1, got {self.roi}")
        if self.animal_area is not None and self.animal_area < 1:
            raise ValueError(f"animal_area: must be >= 1, got {self.animal_area}")
        if not 0 <= self.edge_fraction < 1:
            raise ValueError(f"edge_fraction: must be in [0, 1), got {self.edge_fraction}")
        if not 0 < self.min_area_fraction < 1:
            raise ValueError(f"min_area_fraction: must be in (0, 1), got {self.min_area_fraction}")
        if not 0 <= self.split_thin < 0.5:
            raise ValueError(f"split_thin: must be in [0, 0.5), got {self.split_thin}")
        if self.max_speed <= 0:
            raise ValueError(f"max_speed: must be positive, got {self.max_speed}")
        for name in ("weight_distance", "weight_iou", "weight_area", "relink_margin"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")

    def source_path(self, project: Project, video: VideoSpec) -> Path | None:
        """Where an importer reads this video's masks (``None`` for ``background``)."""
        if self.method == "background":
            return None
        template = self.source or IMPORTERS[self.method].default_source
        try:
            text = template.format(video=video.id)
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(
                f"{project.path}: stages.segment.source: bad template {template!r} "
                f"(use {{video}} for the video id): {exc}"
            ) from exc
        p = Path(text).expanduser()
        return (p if p.is_absolute() else project.path.parent / p).resolve()

    def roi_mask_path(self, project: Project) -> Path | None:
        """The region-of-interest image, resolved against the project file's folder."""
        if self.roi_mask is None:
            return None
        p = Path(self.roi_mask).expanduser()
        return (p if p.is_absolute() else project.path.parent / p).resolve()


def _config(project: Project) -> SegmentConfig:
    return config_from_dict(
        SegmentConfig, project.stages.get("segment"), f"{project.path}: stages.segment"
    )


def _hashable_inputs(path: Path) -> list[Path]:
    """A source path, plus every sub-folder of it (the input hash covers a folder's files only)."""
    if not path.is_dir():
        return [path]
    return [path] + sorted(p for p in path.rglob("*") if p.is_dir())


def _inputs(project: Project, video: VideoSpec) -> list[Path]:
    config = _config(project)
    paths = [video.path]
    src = config.source_path(project, video)
    if src is not None:
        paths += _hashable_inputs(src)
    roi = config.roi_mask_path(project)
    if roi is not None:
        paths.append(roi)
    return paths


STAGE = Stage(
    name="segment",
    upstream=(),
    per_video=True,
    config=SegmentConfig,
    artifacts=(
        Artifact("masks", MASKS_SCHEMA),
        Artifact("tracks", TRACKS_SCHEMA),
        Artifact("quality", QUALITY_SCHEMA),
    ),
    run="stages.segment.run:run",
    code=("stages.segment", "evaluation.mask_quality", "pipeline.video", "pipeline.masks"),
    inputs=_inputs,
    description="agent masks and stable identities (background subtraction or imported masks)",
)
