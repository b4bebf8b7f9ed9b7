"""The pipeline's stages, in execution order.

Each stage module exposes a light declaration ``STAGE`` (see :class:`pipeline.stage.Stage`);
the heavy code runs only when a stage runs.
"""

from __future__ import annotations

from pipeline.stage import Stage

STAGES: list[Stage] = []
