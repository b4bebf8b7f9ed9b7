"""Write (and with ``--now`` submit) a SLURM array job that runs one per-video stage in shards.

Task I of the array runs ``bkind run PROJECT.yaml --stage S --shard I/N``. Shards own
disjoint videos, and every artifact and manifest is written atomically, so the tasks can run
at the same time in one work directory. When all tasks are done, ``bkind status`` shows every
video fresh and a plain ``bkind run`` carries on with the downstream stages.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from pipeline.errors import UsageError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("project", help="project YAML file")
    parser.add_argument(
        "--stage", required=True, help="a per-video stage (segment, heatmaps, features, predict)"
    )
    parser.add_argument("--shards", type=int, required=True, help="number of array tasks")
    parser.add_argument("--partition", help="SLURM partition")
    parser.add_argument("--account", help="SLURM account")
    parser.add_argument("--gpus-per-task", type=int, default=0, help="GPUs per task (default 0)")
    parser.add_argument(
        "--cpus-per-task", type=int, default=4, help="CPU cores per task (default 4)"
    )
    parser.add_argument("--mem", default="16G", help="memory per task (default 16G)")
    parser.add_argument("--time", default="04:00:00", help="time limit per task (default 04:00:00)")
    parser.add_argument("--max-parallel", type=int, help="at most this many tasks at once (%%N)")
    parser.add_argument("--out", help="script path (default WORKDIR/slurm/<stage>.sbatch)")
    parser.add_argument("--now", action="store_true", help="submit with sbatch after writing")


def render_script(
    project_path: Path,
    workdir: Path,
    stage: str,
    shards: int,
    *,
    partition: str | None = None,
    account: str | None = None,
    gpus_per_task: int = 0,
    cpus_per_task: int = 4,
    mem: str = "16G",
    time: str = "04:00:00",
    max_parallel: int | None = None,
    python: str | None = None,
) -> str:
    """The text of the sbatch array script (see the module docstring)."""
    if shards < 1:
        raise UsageError(f"--shards: must be >= 1, got {shards}")
    logs = workdir / "slurm" / "logs"
    array = f"0-{shards - 1}" + (f"%{max_parallel}" if max_parallel else "")
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name=bkind-{stage}",
        f"#SBATCH --array={array}",
        f"#SBATCH --cpus-per-task={cpus_per_task}",
        f"#SBATCH --mem={mem}",
        f"#SBATCH --time={time}",
        f"#SBATCH --output={logs}/{stage}_%A_%a.out",
    ]
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    if account:
        lines.append(f"#SBATCH --account={account}")
    if gpus_per_task:
        lines.append(f"#SBATCH --gpus-per-task={gpus_per_task}")
    python = python or sys.executable
    cmd = " ".join(
        shlex.quote(x) for x in [python, "-m", "bkind", "run", str(project_path), "--stage", stage]
    )
    lines += [
        "set -euo pipefail",
        ': "${SLURM_ARRAY_TASK_ID:?run this script with sbatch, or set SLURM_ARRAY_TASK_ID}"',
        f'exec {cmd} --shard "${{SLURM_ARRAY_TASK_ID}}/{shards}"',
        "",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from bkind.project import Runner, load_project
    from pipeline.runner import RunError
    from pipeline.store import atomic_write_bytes

    project = load_project(args.project)
    runner = Runner(project)
    if args.stage not in runner.stages:
        raise RunError(f"--stage: unknown stage {args.stage!r}; stages: {', '.join(runner.order)}")
    if not runner.stages[args.stage].per_video:
        raise RunError(
            f"--stage {args.stage}: works on the whole project, not per video; run it with bkind run"
        )
    n_videos = len(project.videos)
    if args.shards > n_videos:
        log.warning(
            "%d shards for %d videos: %d tasks will have nothing to do",
            args.shards,
            n_videos,
            args.shards - n_videos,
        )
    text = render_script(
        project.path,
        project.workdir,
        args.stage,
        args.shards,
        partition=args.partition,
        account=args.account,
        gpus_per_task=args.gpus_per_task,
        cpus_per_task=args.cpus_per_task,
        mem=args.mem,
        time=args.time,
        max_parallel=args.max_parallel,
    )
    out = Path(args.out) if args.out else project.workdir / "slurm" / f"{args.stage}.sbatch"
    (project.workdir / "slurm" / "logs").mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, text.encode())
    out.chmod(0o755)
    print(f"wrote {out}")
    if args.now:
        sbatch = shutil.which("sbatch")
        if sbatch is None:
            raise RunError(
                "--now: sbatch is not on PATH (not a SLURM login node?); submit the script by hand"
            )
        res = subprocess.run([sbatch, str(out)], capture_output=True, text=True)
        if res.returncode != 0:
            raise RunError(f"sbatch {out} failed: {res.stderr.strip()}")
        print(res.stdout.strip())
    print(f"then: bkind status {project.path}  (all fresh?)  and  bkind run {project.path}")
    return 0
