"""Where the segment stage's memory goes, phase by phase, for one video of a project.

Runs ``bkind run PROJECT --stage segment --video ID --force`` in this process with each phase
of :func:`stages.segment.run.segment_video` wrapped: the process's resident memory (sampled
every 20 ms by a thread) at the phase's start, its peak inside the phase and at its end, and
the phase's wall time. Run it on a short and a long video of the same footage (for example
the two projects that ``benchmarks/long_video.py`` writes) to see which phase grows with the
video. The input check and the imports are what ``start`` of the first phase shows.

Usage::

    .venv/bin/python benchmarks/segment_memory.py PROJECT.yaml VIDEO_ID [--trim]

Arrow's allocator is chosen by ``ARROW_DEFAULT_MEMORY_POOL`` before pyarrow is imported, as
the ``bkind`` command does (``system`` unless set). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import functools
import os
import resource
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")  # as bkind.cli does

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pyarrow as pa  # noqa: E402

import stages.segment.run as segment_run  # noqa: E402
from bkind.cli import main as bkind_main  # noqa: E402

PHASES = ("fit_model", "_track", "_check_detections", "_relink", "_write_masks", "_write_tracks")


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class _Sampler:
    """The largest resident memory seen since the last :meth:`reset`."""

    def __init__(self, interval: float = 0.02):
        self.peak = _rss_mb()
        self._interval = interval
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            self.peak = max(self.peak, _rss_mb())
            time.sleep(self._interval)

    def reset(self) -> float:
        self.peak = now = _rss_mb()
        return now


def _wrap(name: str, sampler: _Sampler, rows: list[tuple], trim: bool) -> None:
    fn = getattr(segment_run, name)

    @functools.wraps(fn)
    def timed(*args, **kwargs):
        start, t0 = sampler.reset(), time.perf_counter()
        out = fn(*args, **kwargs)
        if trim:  # as the runner does between units: malloc_trim under the system allocator
            pa.default_memory_pool().release_unused()
        end = _rss_mb()
        rows.append((name, start, max(sampler.peak, end), end, time.perf_counter() - t0))
        return out

    setattr(segment_run, name, timed)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("project", type=Path)
    parser.add_argument("video", help="video id")
    parser.add_argument(
        "--trim",
        action="store_true",
        help="hand freed memory back after each phase (Arrow's release_unused: glibc's "
        "malloc_trim under the system allocator): what is live, not what the heap keeps",
    )
    args = parser.parse_args()
    sampler, rows = _Sampler(), []
    for name in PHASES:
        _wrap(name, sampler, rows, args.trim)
    argv = ["-q", "run", str(args.project), "--stage", "segment", "--video", args.video]
    code = bkind_main([*argv, "--force"])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"segment of {args.video} in {args.project} (Arrow pool: {os.environ['ARROW_DEFAULT_MEMORY_POOL']})"
    )
    print("\n| phase | start MB | peak MB | end MB | s |\n|---|---|---|---|---|")
    for name, start, top, end, seconds in rows:
        print(f"| {name} | {start:.1f} | {top:.1f} | {end:.1f} | {seconds:.1f} |")
    print(f"\nprocess peak (ru_maxrss): {peak:.1f} MB")
    return code


if __name__ == "__main__":
    sys.exit(main())
