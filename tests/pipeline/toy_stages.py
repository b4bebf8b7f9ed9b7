"""Small stages used only by the backbone's tests (never part of the product).

``count`` (per video) reads the video's text file and writes one row per line; ``total``
(global) sums every video's rows; ``double`` (per video) doubles ``count``'s values; ``slow``
writes row groups with pauses so a test can kill it half-way.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.stage import Artifact, Stage

COUNT_SCHEMA = pa.schema(
    [("video_id", pa.string()), ("frame", pa.int32()), ("value", pa.float32())]
)
TOTAL_SCHEMA = pa.schema([("video_id", pa.string()), ("total", pa.float64())])


@dataclass(frozen=True)
class CountConfig:
    scale: float = 1.0


@dataclass(frozen=True)
class TotalConfig:
    offset: float = 0.0


@dataclass(frozen=True)
class DoubleConfig:
    factor: int = 2


@dataclass(frozen=True)
class SlowConfig:
    rows: int = 50
    pause: float = 0.0
    fail_at: int = -1


def count(ctx) -> None:
    lines = Path(ctx.video.path).read_text().splitlines()
    values = [float(x) * ctx.config.scale for x in lines]
    ctx.write_table(
        "",
        pa.table(
            {
                "video_id": [ctx.video.id] * len(values),
                "frame": pa.array(range(len(values)), pa.int32()),
                "value": pa.array(values, pa.float32()),
            }
        ),
    )


def total(ctx) -> None:
    ids, totals = [], []
    for v in ctx.videos:
        t = ctx.read_table("count", "", v.id)
        ids.append(v.id)
        totals.append(float(sum(t.column("value").to_pylist())) + ctx.config.offset)
    ctx.write_table("totals", pa.table({"video_id": ids, "total": totals}))


def double(ctx) -> None:
    t = ctx.read_frame("count")
    t["value"] = t["value"] * ctx.config.factor
    ctx.write_table("", t)


def slow(ctx) -> None:
    with ctx.table_writer("") as w:
        for i in range(ctx.config.rows):
            if i == ctx.config.fail_at:
                raise RuntimeError(f"failing on purpose at row group {i}")
            w.write(
                pa.table(
                    {
                        "video_id": [ctx.video.id],
                        "frame": pa.array([i], pa.int32()),
                        "value": pa.array([float(i)], pa.float32()),
                    }
                )
            )
            if ctx.config.pause:
                Path(os.environ.get("SLOW_STARTED", os.devnull)).touch()
                time.sleep(ctx.config.pause)


def _inputs(project, video):
    return [video.path]


COUNT = Stage(
    "count",
    (),
    True,
    CountConfig,
    (Artifact("", COUNT_SCHEMA),),
    run="tests.pipeline.toy_stages:count",
    code=("tests.pipeline.toy_stages",),
    inputs=_inputs,
)
TOTAL = Stage(
    "total",
    ("count",),
    False,
    TotalConfig,
    (Artifact("totals", TOTAL_SCHEMA, per_video=False),),
    run="tests.pipeline.toy_stages:total",
    code=("tests.pipeline.toy_stages",),
)
DOUBLE = Stage(
    "double",
    ("count",),
    True,
    DoubleConfig,
    (Artifact("", COUNT_SCHEMA),),
    run="tests.pipeline.toy_stages:double",
    code=("tests.pipeline.toy_stages",),
)
SLOW = Stage(
    "slow",
    (),
    True,
    SlowConfig,
    (Artifact("", COUNT_SCHEMA),),
    run="tests.pipeline.toy_stages:slow",
    code=("tests.pipeline.toy_stages",),
    inputs=_inputs,
)

TOY_STAGES = [COUNT, TOTAL, DOUBLE]
