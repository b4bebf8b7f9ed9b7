"""DDP agreement on CPU: 2 gloo processes against 1, and with a deliberately wrong rank split.

Uses the ellipse clip and the checks of ``tests/stages/discover/test_ddp.py`` and prints the
measured differences that the test's tolerances are set against (its module docstring).

    python benchmarks/ddp_agreement.py
"""

from __future__ import annotations

import sys
import tempfile
from datetime import date
from pathlib import Path

import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from machine import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from tests.stages.discover import test_ddp as ddp  # noqa: E402
from tests.stages.discover.conftest import render_ellipses, write_video  # noqa: E402


def relative(a: pd.Series, b: pd.Series) -> pd.Series:
    return (a - b).abs() / b.abs().clip(lower=1e-12)


def main() -> None:
    root = Path(tempfile.mkdtemp())
    frames, labels = render_ellipses(48, 64, absent=((10, 2), (11, 2), (12, 2)))
    video, masks = write_video(root, "ell", frames, labels)
    torch.set_num_threads(1)
    cfg = ddp._ellipse_config()
    ref, ref_grads = ddp.train_capturing_gradients(
        ddp._ellipse_data(video, masks, cfg), cfg, root / "single"
    )
    print(
        f"DDP agreement, ellipses 32 px, 8 steps; {cpu_name()}, torch {torch.__version__}, {date.today()}\n"
    )
    print("| run | step-1 loss, relative | step-1 gradient / norm | later steps, max relative |")
    print("|---|---|---|---|")
    for split in ("right", "same-half"):
        got = ddp.run_ranks("agreement_worker", video, masks, root / split, split)
        hist, grads = pd.DataFrame(got["history"]), got["grads"]
        diff = torch.sqrt(sum(((grads[k] - ref_grads[k]) ** 2).sum() for k in grads))
        norm = torch.sqrt(sum((g**2).sum() for g in ref_grads.values()))
        first = max(relative(hist[c], ref.history[c]).iloc[0] for c in ddp.LOSS_TERMS)
        later = max(relative(hist[c], ref.history[c]).iloc[1:].max() for c in ddp.LOSS_TERMS)
        name = "2 processes against 1" if split == "right" else "both ranks on the first half"
        print(f"| {name} | {first:.1e} | {float(diff / norm):.1e} | {later:.1e} |")


if __name__ == "__main__":
    main()
