"""The pipeline's stages, in execution order.

Each stage module exposes a light declaration ``STAGE`` (see :class:`pipeline.stage.Stage`);
the heavy code runs only when a stage runs.
"""

from __future__ import annotations

from pipeline.stage import Stage
from stages.classify import STAGE as CLASSIFY
from stages.discover import STAGE as DISCOVER
from stages.evaluate import STAGE as EVALUATE
from stages.features import STAGE as FEATURES
from stages.heatmaps import STAGE as HEATMAPS
from stages.predict import STAGE as PREDICT
from stages.segment import STAGE as SEGMENT

STAGES: list[Stage] = [SEGMENT, DISCOVER, HEATMAPS, FEATURES, CLASSIFY, PREDICT, EVALUATE]
