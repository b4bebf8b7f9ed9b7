"""Settings of a synthetic dataset, validated when the :class:`SynthConfig` is built."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from pipeline.errors import BkindError

MAX_AGENTS = 20
MIN_SIZE = 64
MAX_SIZE = 4096
APPEARANCES = ("same", "different")
BODIES = ("mouse", "fly")
FRAME_FORMATS = ("mp4", "png")
REST_PARTS = ("start", "middle", "end")


class SynthConfigError(BkindError):
    """A :class:`SynthConfig` field has a bad value; the message names the field."""


def _int(name: str, value: Any, lo: int, hi: int | None = None) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise SynthConfigError(f"SynthConfig.{name}: expected an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        span = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise SynthConfigError(f"SynthConfig.{name}: must be {span}, got {value}")


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise SynthConfigError(
            f"SynthConfig.{name}: must be one of {', '.join(choices)}, got {value!r}"
        )


def _bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise SynthConfigError(f"SynthConfig.{name}: expected True or False, got {value!r}")


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Parameters
    ----------
    agents
        Animals per video, 1..20. Agent slot ``n`` (1-based) is the identity in every table.
    frames
        Frames per video.
    videos
        Number of videos (at least 2: the last ``test_videos`` are the test split).
    width, height
        Frame size in pixels (64..4096; even for mp4, which the codec needs).
    fps
        Frame rate; behaviour durations and speeds are in seconds, so this sets the sampling.
    appearance
        ``same``: every agent has identical colour and texture (the hard case);
        ``different``: a black and a white animal (then further distinct coats).
    body
        ``mouse`` (8 keypoints) or ``fly`` (13 keypoints, the SLEAP fly skeleton).
    seed
        Seed of everything random; the same config gives identical tables and frames.
    blur
        Slight Gaussian optical blur of each frame.
    leave_fov
        The camera sees only part of the arena: agents sometimes walk out of view and return.
    frame_format
        ``mp4`` (OpenCV ``mp4v``) or ``png`` (a folder of lossless frames per video).
    test_videos
        How many of the last videos form the test split.
    body_length
        Body length (mouse: nose to tail base; fly: head to abdomen tip) as a fraction of
        ``min(width, height)``; ``None`` picks 0.28 for up to 2 agents and shrinks it for
        crowds so the arena keeps room to move.
    noise
        Standard deviation of the sensor noise in grey levels (0..255 scale).
    rest
        Thirds of each video (``start``, ``middle``, ``end``) in which every animal rests,
        perfectly still (only sensor noise and lighting change), as resting flies or
        sleeping mice do; the rest of the motion is delayed, not cut. Empty: no such bouts
        (the default, which leaves the output of every seed as it was).
    huddle_s
        Seconds of a huddle in the middle of each video's motion (between its rests): every animal walks to one spot and
        stays there, pressed against the others, nearly still (labelled ``other``). 0: none.
    """

    agents: int = 2
    frames: int = 900
    videos: int = 2
    width: int = 256
    height: int = 256
    fps: float = 30.0
    appearance: str = "same"
    body: str = "mouse"
    seed: int = 0
    blur: bool = True
    leave_fov: bool = False
    frame_format: str = "mp4"
    test_videos: int = 1
    body_length: float | None = None
    noise: float = 4.0
    rest: tuple[str, ...] = ()
    huddle_s: float = 0.0

    def __post_init__(self) -> None:
        _int("agents", self.agents, 1, MAX_AGENTS)
        _int("frames", self.frames, 1)
        _int("videos", self.videos, 2)
        _int("width", self.width, MIN_SIZE, MAX_SIZE)
        _int("height", self.height, MIN_SIZE, MAX_SIZE)
        _int("seed", self.seed, 0)
        _int("test_videos", self.test_videos, 1, self.videos - 1)
        if (
            not isinstance(self.fps, int | float)
            or isinstance(self.fps, bool)
            or not math.isfinite(self.fps)
            or not 1.0 <= self.fps <= 1000.0
        ):
            raise SynthConfigError(
                f"SynthConfig.fps: must be a number in 1..1000, got {self.fps!r}"
            )
        _choice("appearance", self.appearance, APPEARANCES)
        _choice("body", self.body, BODIES)
        _choice("frame_format", self.frame_format, FRAME_FORMATS)
        _bool("blur", self.blur)
        _bool("leave_fov", self.leave_fov)
        if self.frame_format == "mp4" and (self.width % 2 or self.height % 2):
            raise SynthConfigError(
                f"SynthConfig.width/height: mp4 needs even frame sizes, got "
                f"{self.width}x{self.height} (use an even size or frame_format='png')"
            )
        if self.body_length is not None and (
            not isinstance(self.body_length, int | float)
            or isinstance(self.body_length, bool)
            or not 0.05 <= self.body_length <= 0.5
        ):
            raise SynthConfigError(
                f"SynthConfig.body_length: must be a fraction in 0.05..0.5 or None, "
                f"got {self.body_length!r}"
            )
        if (
            not isinstance(self.noise, int | float)
            or isinstance(self.noise, bool)
            or not 0.0 <= self.noise <= 50.0
        ):
            raise SynthConfigError(f"SynthConfig.noise: must be in 0..50, got {self.noise!r}")
        if not isinstance(self.rest, tuple | list) or isinstance(self.rest, str):
            raise SynthConfigError(
                f"SynthConfig.rest: expected a list of {', '.join(REST_PARTS)}, got {self.rest!r}"
            )
        object.__setattr__(self, "rest", tuple(self.rest))
        for part in self.rest:
            _choice("rest", part, REST_PARTS)
        if len(set(self.rest)) != len(self.rest):
            raise SynthConfigError(f"SynthConfig.rest: a part is named twice in {self.rest!r}")
        if (
            not isinstance(self.huddle_s, int | float)
            or isinstance(self.huddle_s, bool)
            or not 0.0 <= self.huddle_s <= self.frames / self.fps
        ):
            raise SynthConfigError(
                f"SynthConfig.huddle_s: must be in 0..{self.frames / self.fps:g} (the video's "
                f"length in seconds), got {self.huddle_s!r}"
            )
        if self.huddle_s > 0 and self.agents < 2:
            raise SynthConfigError("SynthConfig.huddle_s: a huddle needs at least 2 agents")

    @property
    def body_length_px(self) -> float:
        """Body length in pixels (see ``body_length``)."""
        frac = self.body_length
        if frac is None:
            frac = 0.28 * min(1.0, math.sqrt(2.0 / self.agents))
        return frac * min(self.width, self.height)

    def video_id(self, index: int) -> str:
        """The id of video ``index`` (``synth00``, ``synth01``, ...)."""
        if not 0 <= index < self.videos:
            raise IndexError(f"video index {index} out of range 0..{self.videos - 1}")
        return f"synth{index:02d}"

    def split(self, index: int) -> str:
        """``train`` for the first videos, ``test`` for the last ``test_videos``."""
        return "test" if index >= self.videos - self.test_videos else "train"

    def to_dict(self) -> dict[str, Any]:
        """The settings as a plain dict (for provenance files).

        The opt-in behaviours (``rest``, ``huddle_s``) appear only when used, so the
        provenance of a dataset made without them stays byte for byte what it was.
        """
        out = asdict(self)
        out["rest"] = list(self.rest)
        for name in ("rest", "huddle_s"):
            if not out[name]:
                del out[name]
        return out
