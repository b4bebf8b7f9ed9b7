import subprocess
import sys
from pathlib import Path

from bkind.commands.submit import render_script
from bkind.project import Runner, load_project
from tests.conftest import write_project
from tests.pipeline.toy_stages import TOY_STAGES

REPO = Path(__file__).resolve().parents[2]


def test_script_has_array_and_one_task_command_per_shard(tmp_path):
    text = render_script(
        tmp_path / "p.yaml",
        tmp_path / "work",
        "heatmaps",
        5,
        partition="gpu",
        gpus_per_task=1,
        max_parallel=2,
    )
    assert "#SBATCH --array=0-4%2" in text
    assert "#SBATCH --partition=gpu" in text and "#SBATCH --gpus-per-task=1" in text
    assert '--stage heatmaps --shard "${SLURM_ARRAY_TASK_ID}/5"' in text
    assert text.startswith("#!/bin/bash\n")


def test_concurrent_shards_write_everything_and_lose_nothing(tmp_path):
    path = write_project(tmp_path, {f"v{i:02d}": f"{i}\n{i + 1}\n" for i in range(12)})
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from pipeline.config import load_project; from pipeline.runner import Runner;"
        "from tests.pipeline.toy_stages import TOY_STAGES as S;"
        "Runner(load_project(sys.argv[2], stages=S), stages=S).run(shard=(int(sys.argv[3]), 4))"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(REPO), str(path), str(i)])
        for i in range(4)
    ]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0, 0]
    runner = Runner(load_project(path, stages=TOY_STAGES), stages=TOY_STAGES)
    table = {(s.stage, s.video): s.state for s in runner.status_table()}
    per_video = {k: v for k, v in table.items() if k[1] is not None}
    assert len(per_video) == 24 and set(per_video.values()) == {"fresh"}
    assert table[("total", None)] == "missing"  # global stages wait for a plain run
    assert [m["stage"] for m in runner.run()] == ["total"]
