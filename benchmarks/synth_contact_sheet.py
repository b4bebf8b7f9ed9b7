"""Make ``docs/synth_contact_sheet.png``: synthetic frames with their exact ground truth.

Rows: two same-appearance mice (the default), a black and a white mouse, two flies, and six
mice in a view they can leave. Each tile shows mask outlines, skeleton and keypoints per agent
(filled: visible, ring: hidden) and the behaviour label of the frame.

    .venv/bin/python benchmarks/synth_contact_sheet.py [OUT.png]
"""

from __future__ import annotations

import sys
from pathlib import Path

from evaluation.synth import SynthConfig, World
from evaluation.synth.sheet import contact_sheet, pick_frames


def main(out: str = "docs/synth_contact_sheet.png") -> None:
    rows = []
    for seed, kwargs in ((1, {}), (2, {"appearance": "different"}), (3, {"body": "fly"})):
        world = World(SynthConfig(frames=900, seed=seed, **kwargs), 0)
        rows.append((world, pick_frames(world)))
    crowd = World(SynthConfig(frames=900, seed=1, agents=6, leave_fov=True), 0)
    rows.append((crowd, [60, 200, 340, 480, 620]))
    contact_sheet(rows, out)
    print(Path(out).resolve())


if __name__ == "__main__":
    main(*sys.argv[1:])
