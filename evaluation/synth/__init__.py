"""Synthetic multi-animal world with exact ground truth (``bkind synth``).

>>> from evaluation.synth import SynthConfig, make_dataset
>>> project_yaml = make_dataset("out", SynthConfig(agents=2, frames=900))  # doctest: +SKIP

Modules: :mod:`~evaluation.synth.config` (settings), :mod:`~evaluation.synth.behaviour`
(schedule and label share ranges), :mod:`~evaluation.synth.bodies` (articulated bodies),
:mod:`~evaluation.synth.world` (motion and rendering, streaming), :mod:`~evaluation.synth.render`
(arena, lighting, noise), :mod:`~evaluation.synth.dataset` (files on disk),
:mod:`~evaluation.synth.sheet` (contact sheet).

Why it lives in :mod:`evaluation`: it is a data source whose whole point is the answer key
(exact keypoints, masks, identities and behaviour labels for every frame), and the tool is
judged against it: the demo, the benchmarks and the tests score every stage on it. It depends
only on the framework's file contracts (:mod:`pipeline`), never on a stage or on the scoring
code, so any stage can be tested on it and it cannot drift with what it tests. It is not a
stage (nothing in a user's project is computed by it), and a top-level ``synth`` package would
add a generic import name beside the four the design keeps.
"""

from evaluation.synth.behaviour import BEHAVIOURS, BOUTS, LABELS, OTHER
from evaluation.synth.config import SynthConfig, SynthConfigError
from evaluation.synth.dataset import KEYPOINTS_GT_SCHEMA, LABELS_SCHEMA, make_dataset
from evaluation.synth.world import SynthFrame, World

__all__ = [
    "BEHAVIOURS",
    "BOUTS",
    "KEYPOINTS_GT_SCHEMA",
    "LABELS",
    "LABELS_SCHEMA",
    "OTHER",
    "SynthConfig",
    "SynthConfigError",
    "SynthFrame",
    "World",
    "make_dataset",
]
