"""Per-agent measurements (area, box, centroid, moment ellipse) and the tracks table.

The head/tail axis that the ``heading`` column is resolved from is measured on the agent's
*body core* when there is one (:func:`core_shape`): the mask's pixels of strong contrast. A mask
grown to include spread wings and legs can be nearly round, or longest across the wings, while
the bright (or dark) body inside it stays an elongated ellipse along the animal. On the test
frames of the shared fly videos (``benchmarks/real_flies.py``) the head/tail sign was right in
97.9% (centered_pair) and 99.7% (fly_pair_3000) of frames with the core axis, against 87.4%
and 95.8% with the whole mask.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa
from scipy import ndimage

from stages.segment import ABSENT, TRACKS_SCHEMA
from stages.segment.heading import resolve_heading


@dataclass
class Shape:
    """Measurements of one agent's mask in one frame (see the tracks contract)."""

    area: int
    x0: int
    y0: int
    x1: int
    y1: int
    cx: float
    cy: float
    angle: float
    major: float
    minor: float


ABSENT_SHAPE = Shape(0, -1, -1, -1, -1, math.nan, math.nan, math.nan, math.nan, math.nan)

CORE_MIN_FRACTION = 0.2
"""A body core smaller than this fraction of its mask (or than 5 px) is not trusted."""

_OPEN3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def measure(mask: np.ndarray, x_off: int = 0, y_off: int = 0) -> Shape:
    """Measure a boolean mask whose top-left pixel is at ``(x_off, y_off)`` of the frame.

    An empty mask gives :data:`ABSENT_SHAPE`.
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return ABSENT_SHAPE
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    area = int(m["m00"])
    cx = m["m10"] / m["m00"]
    cy = m["m01"] / m["m00"]
    mu20, mu02, mu11 = m["mu20"] / area, m["mu02"] / area, m["mu11"] / area
    common = math.sqrt(max(((mu20 - mu02) / 2) ** 2 + mu11**2, 0.0))
    lam1 = (mu20 + mu02) / 2 + common
    lam2 = max((mu20 + mu02) / 2 - common, 0.0)
    angle = 0.5 * math.atan2(2 * mu11, mu20 - mu02)
    if angle <= -math.pi / 2:
        angle += math.pi
    return Shape(
        area=area,
        x0=int(xs.min()) + x_off,
        y0=int(ys.min()) + y_off,
        x1=int(xs.max()) + 1 + x_off,
        y1=int(ys.max()) + 1 + y_off,
        cx=cx + x_off,
        cy=cy + y_off,
        angle=angle,
        major=4 * math.sqrt(lam1),
        minor=4 * math.sqrt(lam2),
    )


def core_shape(mask: np.ndarray, core: np.ndarray, x_off: int = 0, y_off: int = 0) -> Shape | None:
    """The shape of a mask's body core (``core & mask``), or ``None`` when it is too small.

    ``mask`` and ``core`` are boolean arrays of the same shape whose top-left pixel is at
    ``(x_off, y_off)`` of the frame. The core is opened with a 3x3 disc first, so thin
    strong-contrast slivers (a leg, an edge) do not decide the axis.
    """
    body = cv2.morphologyEx((mask & core).astype(np.uint8), cv2.MORPH_OPEN, _OPEN3)
    n = int(body.sum())
    if n < max(5, CORE_MIN_FRACTION * int(mask.sum())):
        return None
    return measure(body.astype(bool), x_off, y_off)


def contrast_core(mask: np.ndarray, gray: np.ndarray, polarity: str = "auto") -> np.ndarray:
    """The body core of a mask from the frame alone: its Otsu-brighter (or darker) pixels.

    For masks made elsewhere (imports), where there is no background model. ``gray`` is the
    frame cut to the same box as ``mask`` plus a margin of at least 2 px where the box allows
    (the ring around the mask decides the polarity when ``polarity`` is ``auto``: the body is
    the side of the Otsu threshold that differs from its surroundings).
    """
    if mask.shape != gray.shape:
        raise ValueError(f"contrast_core: mask {mask.shape} and frame {gray.shape} differ")
    vals = gray[mask]
    if len(vals) < 5:
        return mask.copy()
    t = cv2.threshold(vals.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0]
    if polarity in ("auto", "both"):  # per mask: a scene may hold animals of both kinds
        ring = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~mask
        around = float(gray[ring].mean()) if ring.any() else float(vals.min())
        polarity = "light-on-dark" if float(vals.mean()) >= around else "dark-on-light"
    return mask & ((gray > t) if polarity == "light-on-dark" else (gray <= t))


def measure_label_map(labels: np.ndarray, n_agents: int) -> dict[int, Shape]:
    """Shapes of slots 1..n_agents in a label map (slots that are missing are absent)."""
    out = {}
    boxes = ndimage.find_objects(labels.astype(np.int32, copy=False), max_label=n_agents)
    for slot, box in enumerate(boxes, start=1):
        if box is None:
            out[slot] = ABSENT_SHAPE
            continue
        ys, xs = box
        out[slot] = measure(labels[box] == slot, xs.start, ys.start)
    return out


class TrackRows:
    """Accumulates tracks rows column by column and emits Arrow tables.

    The ``heading`` column is derived when the table is made, from each agent's whole track
    (:func:`stages.segment.heading.resolve_heading`, centroid differences over
    ``heading_lag`` frames each side), on the axis of each row's ``axis`` shape (the body core)
    where one was given and on the mask's own ellipse otherwise.
    """

    _COLUMNS = [f.name for f in TRACKS_SCHEMA if f.name != "heading"]

    def __init__(self, video_id: str, heading_lag: int = 1):
        self.video_id = video_id
        self.heading_lag = heading_lag
        # Typed arrays, 8 bytes a value, not lists of Python numbers (32 bytes and more): an
        # hour of video is millions of rows (benchmarks/long_video.py).
        self._cols: dict[str, array] = {
            c: array("d" if pa.types.is_floating(TRACKS_SCHEMA.field(c).type) else "q")
            for c in self._COLUMNS
            if c != "video_id"
        }
        self._axis = (array("d"), array("d"))  # angle, major / minor: for the heading

    def __len__(self) -> int:
        return len(self._cols["frame"])

    def add(
        self,
        frame: int,
        agent: int,
        shape: Shape,
        score: float,
        flags: int,
        axis: Shape | None = None,
    ) -> None:
        """Append one row; an absent shape always carries the :data:`ABSENT` flag.

        ``axis``: the shape whose ellipse gives the head/tail axis (see :func:`core_shape`);
        ``None``: the mask's own.
        """
        if shape.area == 0:
            flags |= ABSENT
            score = 0.0
        c = self._cols
        c["frame"].append(frame)
        c["agent"].append(agent)
        for name in ("area", "x0", "y0", "x1", "y1", "cx", "cy", "angle", "major", "minor"):
            c[name].append(getattr(shape, name))
        c["score"].append(score)
        c["flags"].append(flags)
        a = shape if axis is None or shape.area == 0 else axis
        self._axis[0].append(a.angle)
        self._axis[1].append(a.major / a.minor if a.minor > 0 else math.inf)

    def table(self) -> pa.Table:
        """The rows so far as a table of :data:`TRACKS_SCHEMA`."""
        arrays = [pa.array([self.video_id] * len(self), pa.string())]
        for f in TRACKS_SCHEMA:
            if f.name == "heading":
                arrays.append(pa.array(self._headings(), f.type))
            elif f.name != "video_id":
                values = np.frombuffer(self._cols[f.name], self._cols[f.name].typecode)
                arrays.append(pa.array(values.astype(f.type.to_pandas_dtype()), f.type))
        return pa.Table.from_arrays(arrays, schema=TRACKS_SCHEMA)

    def _headings(self) -> np.ndarray:
        c = {k: np.frombuffer(v, v.typecode) for k, v in self._cols.items()}
        angle, elongation = (np.frombuffer(a, np.float64) for a in self._axis)
        present = (c["flags"] & ABSENT) == 0
        return headings(
            c["frame"], c["agent"], c["cx"], c["cy"], angle, elongation, present, self.heading_lag
        )


def headings(
    frame: np.ndarray,
    agent: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    angle: np.ndarray,
    elongation: np.ndarray,
    present: np.ndarray,
    lag: int,
) -> np.ndarray:
    """The ``heading`` column of tracks rows: each agent's whole track, in frame order.

    ``angle`` and ``elongation`` are those of each row's head/tail axis (the body core's
    ellipse where one was measured, else the mask's); see
    :func:`stages.segment.heading.resolve_heading`.
    """
    out = np.full(len(frame), np.nan, np.float32)
    for a in np.unique(agent):
        rows = np.flatnonzero(agent == a)
        rows = rows[np.argsort(frame[rows], kind="stable")]
        out[rows] = resolve_heading(
            cx[rows],
            cy[rows],
            angle[rows],
            present[rows],
            frames=frame[rows],
            lag=lag,
            elongation=elongation[rows],
        )
    return out
