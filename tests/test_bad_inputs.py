"""Bad input, one row each: how to build it, the command run on it, the message it must produce.

This module checks the README's reliability promise ("errors name the file, key, video, frame
or column"): every row builds a small bad project or source file under a temporary folder,
runs one ``bkind`` command (or a pipeline function) on it and asserts the exit code, the
message (a regex) and, for an error, that it is one line without a traceback. To cover a new
case, add a row to ``CASES`` (or ``PIPELINE_CASES`` for a case that needs stages to run).
"""

from __future__ import annotations

import logging
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from bkind.cli import main
from pipeline.errors import BkindError

SIZE = 32  # frames are SIZE x SIZE pixels
N = 10  # frames per video unless a row says otherwise


# ------------------------------------------------------------------ builders


def frames(folder: Path, n: int = N, names: list[str] | None = None) -> Path:
    """A folder of grey PNG frames, named 000000.png ... or ``names``."""
    folder.mkdir(parents=True, exist_ok=True)
    img = np.full((SIZE, SIZE, 3), 90, np.uint8)
    for name in names or [f"{i:06d}.png" for i in range(n)]:
        cv2.imwrite(str(folder / name), img)
    return folder


def project(root: Path, videos: list[dict] | None = None, **top) -> list[str]:
    """``project.yaml`` under ``root`` (one 10-frame video ``v`` by default); its path."""
    if videos is None:
        frames(root / "v")
        videos = [{"id": "v", "path": "v", "split": "train"}]
    doc = {"workdir": "work", "agents": 2, **top, "videos": videos}
    path = root / "project.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def folder(root: Path, n: int = N, names: list[str] | None = None) -> str:
    """A project whose video ``v`` is the frame folder ``f`` (``n`` frames, or ``names``)."""
    frames(root / "f", n, names)
    return project(root, [{"id": "v", "path": "f", "split": "train"}])


def ids(root: Path, *video_ids: str) -> str:
    """A project with these video ids (alternately train and test), all of one video."""
    frames(root / "v")
    splits = ("train", "test")
    return project(
        root, [{"id": v, "path": "v", "split": splits[i % 2]} for i, v in enumerate(video_ids)]
    )


def labels(root: Path, df: pd.DataFrame | None = None) -> str:
    """A project whose video ``v`` has the labels ``df`` (default: 'a' on frames 0..4)."""
    if df is None:
        df = pd.DataFrame({"video_id": "v", "frame": np.arange(5), "behavior": "a"})
    df.to_parquet(root / "labels.parquet")
    frames(root / "v")
    return project(root, [{"id": "v", "path": "v", "split": "train", "labels": "labels.parquet"}])


def keypoints(root: Path, **columns) -> str:
    """A project whose video ``v`` has keypoints_gt: 2 agents x 1 keypoint per frame."""
    n = 2 * N
    df = pd.DataFrame(
        {
            "video_id": "v",
            "frame": np.repeat(np.arange(N), 2),
            "agent": np.tile([1, 2], N),
            "keypoint": "nose",
            "x": np.full(n, 10.0),
            "y": np.full(n, 20.0),
        }
    )
    for name, value in columns.items():
        if value is None:
            df = df.drop(columns=name)
        else:
            df[name] = value
    df.to_parquet(root / "kp.parquet")
    frames(root / "v")
    return project(root, [{"id": "v", "path": "v", "split": "train", "keypoints_gt": "kp.parquet"}])


def masks(root: Path, height: int = SIZE, width: int = SIZE) -> str:
    """A project whose video ``v`` has masks_gt rows of the given frame size."""
    pd.DataFrame(
        {
            "video_id": "v",
            "frame": np.arange(N, dtype=np.int32),
            "height": np.int32(height),
            "width": np.int32(width),
            "labels_png": [b""] * N,
        }
    ).to_parquet(root / "masks.parquet")
    frames(root / "v")
    return project(root, [{"id": "v", "path": "v", "split": "train", "masks_gt": "masks.parquet"}])


def not_parquet(project_file: str, path: Path) -> str:
    """``project_file``, with ``path`` overwritten by text that is not Parquet."""
    path.write_text("frame,height,width\n0,32,32\n")
    return project_file


def sleap_file(root: Path, n_frames: int, nodes=("head", "tail")) -> Path:
    """A SLEAP analysis HDF5 (two tracks), points inside a SIZE x SIZE frame."""
    from tests.pipeline.formats.conftest import write_sleap_analysis

    xy = np.full((n_frames, 2, len(nodes), 2), 12.0)
    return write_sleap_analysis(root / "s.analysis.h5", xy, list(nodes), ["t0", "t1"])


def dlc_csv(root: Path, n_frames: int, bodyparts=("snout", "tail")) -> Path:
    """A multi-animal DeepLabCut csv (two mice), points inside a SIZE x SIZE frame."""
    cols = [(i, b) for i in ("m1", "m2") for b in bodyparts]
    lines = [
        ",".join(["scorer"] + ["DLC"] * 3 * len(cols)),
        ",".join(["individuals"] + [i for i, _ in cols for _ in range(3)]),
        ",".join(["bodyparts"] + [b for _, b in cols for _ in range(3)]),
        ",".join(["coords"] + ["x", "y", "likelihood"] * len(cols)),
    ]
    lines += [",".join([str(f)] + ["12.0", "14.0", "0.9"] * len(cols)) for f in range(n_frames)]
    path = root / "p.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def calms21(root: Path, n_frames: int, video_frames: int) -> Path:
    """A CalMS21 release with one train sequence of ``n_frames``, its video ``video_frames``."""
    from tests.pipeline.formats.conftest import (
        calms21_sequence,
        write_calms21_release,
        write_video,
    )

    seq = calms21_sequence(
        np.full((n_frames, 2, 7, 2), 12.0), np.ones((n_frames, 2, 7)), np.zeros(n_frames)
    )
    write_calms21_release(
        root / "c",
        {"train": {"task1/train/m1": seq}},
        lambda path, split, name: write_video(path, video_frames, size=(SIZE, SIZE)),
    )
    return root / "c"


def raw(root: Path, data: bytes | str, command: str = "check") -> list[str]:
    """``project.yaml`` with exactly these bytes (a 10-frame video ``v`` beside it)."""
    frames(root / "v")
    path = root / "project.yaml"
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return [command, str(path)]


VIDEO_V = "videos:\n  - {id: v, path: v, split: train}\n"


def synth(root: Path, agents: int) -> str:
    """A synthetic two-mouse video (40 frames) in a project that says ``agents``."""
    from evaluation.synth import SynthConfig, make_dataset

    cfg = SynthConfig(frames=40, videos=2, width=96, height=96, frame_format="png", seed=1)
    path = make_dataset(root, cfg)
    doc = yaml.safe_load(path.read_text())
    doc["agents"], doc["videos"] = agents, doc["videos"][:1]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def evaluate_with(root: Path, change: Callable[[pd.DataFrame], pd.DataFrame]) -> Callable:
    """The evaluate stage (on stand-in upstream stages) after ``change`` to the test GT."""
    from tests.stages.test_classify import run_stages
    from tests.stages.test_evaluate import STAGES
    from tests.stages.test_evaluate import project as evaluate_project

    path = evaluate_project(root, labelled=set())
    gt = root / "gt" / "v2.parquet"  # v2 is the test video
    change(pd.read_parquet(gt)).to_parquet(gt)
    return lambda: run_stages(path, STAGES)


def stage_file_id(root: Path, video_id: str) -> Callable:
    """Loading a project with ``video_id`` against a global stage that also writes one file
    per video (``<id>.parquet`` beside its own ``history.parquet``).

    The product's stages have no such pair any more (classify's per-video tables became the
    per-video predict stage's), so a stand-in stage declares it.
    """
    from dataclasses import dataclass as _dataclass

    import pyarrow as pa

    from pipeline.config import load_project
    from pipeline.stage import Artifact, Stage

    @_dataclass(frozen=True)
    class NoConfig:
        pass

    table = pa.schema([("video_id", pa.string())])
    tally = Stage(
        "tally",
        (),
        False,
        NoConfig,
        (Artifact("", table), Artifact("history", table, per_video=False)),
        run="tests.test_bad_inputs:no_such_function",
    )
    path = ids(root, video_id)
    return lambda: load_project(path, [tally])


def _past_the_end(df: pd.DataFrame) -> pd.DataFrame:
    last = df[df.frame == df.frame.max()]
    return pd.concat([df, last.assign(frame=last.frame + 1), last.assign(frame=last.frame + 2)])


# ------------------------------------------------------------------ the table


@dataclass(frozen=True)
class Case:
    """One bad input.

    Attributes
    ----------
    name
        What is wrong (the test id).
    build
        Writes the bad input under the given folder; returns the ``bkind`` arguments, or a
        function to call (for stages on stand-in upstream stages; a
        :class:`~pipeline.errors.BkindError` it raises counts as the error line).
    expect
        Regex the message must match: the error line on stderr (``kind="error"``), a WARNING
        log record (``"warning"``) or stdout (``"stdout"``).
    kind
        ``error`` (exit 1), ``warning`` (exit 0) or ``stdout`` (exit ``code``).
    code
        Exit code for ``kind="stdout"``.
    after
        Extra check on the folder after the command (e.g. that no stage ran).
    """

    name: str
    build: Callable[[Path], list[str] | Callable[[], object]]
    expect: str
    kind: str = "error"
    code: int = 1
    after: Callable[[Path], bool] | None = None


def _no_stage_ran(root: Path) -> bool:
    return not any((root / "work" / s).exists() for s in ("segment", "discover", "heatmaps"))


CASES = [
    # 1. frame folders: ordered by the number in the names; names without one refused
    Case(
        "frame-file-without-number",
        lambda r: ["check", folder(r, names=["0.png", "1.png", "cover.png"])],
        r"/f: frame file 'cover\.png' has no frame number",
    ),
    Case(
        "frame-files-of-two-patterns",
        lambda r: ["check", folder(r, names=["frame_0.png", "frame_1.png", "img_2.png"])],
        r"/f: frame files follow 2 name patterns \(e\.g\. 'frame_0\.png' and 'img_2\.png'\)",
    ),
    # 2. a gap in a frame folder is an error naming the missing frame, never a shift
    Case(
        "frame-folder-with-a-gap",
        lambda r: ["run", folder(r, names=[f"{i:06d}.png" for i in range(60) if i != 30])],
        r"/f: frame 30 is missing: no file numbered 30 between '000029\.png' and '000031\.png'",
    ),
    # 3. video ids: no collision with a stage's own files, none differing only in case
    Case(
        "video-id-of-a-stage-file",
        lambda r: stage_file_id(r, "history"),
        r"project\.yaml: videos\[0\]\.id: video id 'history' is not usable: its file "
        r"tally/history\.parquet would be the stage's own history\.parquet",
    ),
    Case(
        "video-ids-differing-in-case",
        lambda r: ["check", ids(r, "a", "A")],
        r"videos\[1\]\.id: video id 'A' differs from 'a' \(videos\[0\]\) only in case",
    ),
    # 4. frame and coordinate ranges of side inputs against the video
    Case(
        "labels-past-the-video",
        lambda r: [
            "run",
            labels(
                r, pd.DataFrame({"video_id": "v", "frame": np.arange(500, 530), "behavior": "a"})
            ),
        ],
        r"labels\.parquet: labels of video 'v' reach frame 529, but the video has 10 frames",
        after=_no_stage_ran,
    ),
    Case(
        "labels-one-frame-past-the-video",
        lambda r: [
            "check",
            labels(r, pd.DataFrame({"video_id": "v", "frame": np.arange(11), "behavior": "a"})),
        ],
        r"labels\.parquet: labels of video 'v' reach frame 10, but the video has 10 frames .*"
        r"ignored",
        kind="warning",
    ),
    Case(
        "keypoints-outside-the-frame",
        lambda r: ["check", keypoints(r, x=np.full(2 * N, 1000.0))],
        r"kp\.parquet: keypoints_gt of video 'v': 20 visible point\(s\) lie outside the 32x32 "
        r"frame \(e\.g\. x=1000\.0",
    ),
    Case(
        "keypoints-just-outside-the-frame",
        lambda r: ["check", keypoints(r, x=np.full(2 * N, 34.0))],
        r"kp\.parquet: keypoints_gt of video 'v': 20 visible point\(s\) lie outside the 32x32",
        kind="warning",
    ),
    Case(
        "keypoints-past-the-video",
        lambda r: ["check", keypoints(r, frame=np.repeat(np.arange(100, 100 + N), 2))],
        r"kp\.parquet: keypoints_gt of video 'v' reach frame 109, but the video has 10 frames",
    ),
    Case(
        "masks-of-another-frame-size",
        lambda r: ["check", masks(r, height=64, width=48)],
        r"masks\.parquet: masks_gt of video 'v': frame 0 is 48x64, the video is 32x32",
    ),
    Case(
        "masks-not-parquet",
        lambda r: ["check", not_parquet(masks(r), r / "masks.parquet")],
        r"masks\.parquet: masks_gt is not a readable Parquet file",
    ),
    Case(
        "sleap-import-longer-than-the-video",
        lambda r: [
            "import",
            "sleap",
            str(sleap_file(r, 600)),
            "--video",
            str(frames(r / "v")),
            "--out",
            str(r / "p"),
        ],  # fmt: skip
        r"s\.analysis\.h5 \(video .*/v\): keypoints_gt of video 'v' reach frame 599, but the "
        r"video has 10 frames",
    ),
    Case(
        "dlc-import-longer-than-the-video",
        lambda r: [
            "import",
            "dlc",
            str(dlc_csv(r, 1000)),
            "--video",
            str(frames(r / "v")),
            "--out",
            str(r / "p"),
        ],  # fmt: skip
        r"p\.csv \(video .*/v\): keypoints_gt of video 'v' reach frame 999, but the video has "
        r"10 frames",
    ),
    Case(
        "calms21-import-longer-than-the-video",
        lambda r: ["import", "calms21", str(calms21(r, 500, 120)), "--out", str(r / "p")],
        r"calms21_task1_train\.json:task1/train/m1 \(video .*m1\.mp4\): .* of video 'm1' reach "
        r"frame 499, but the video has 120 frames",
    ),
    # 5. imports refuse duplicated body-part / node names
    Case(
        "dlc-duplicate-body-part",
        lambda r: [
            "import",
            "dlc",
            str(dlc_csv(r, N, ("snout", "snout", "tail"))),
            "--video",
            str(frames(r / "v")),
            "--out",
            str(r / "p"),
        ],  # fmt: skip
        r"p\.csv: body part 'snout' appears twice",
    ),
    Case(
        "sleap-duplicate-node",
        lambda r: [
            "import",
            "sleap",
            str(sleap_file(r, N, ("head", "head"))),
            "--video",
            str(frames(r / "v")),
            "--out",
            str(r / "p"),
        ],  # fmt: skip
        r"s\.analysis\.h5: node name 'head' appears twice",
    ),
    # 6. every input is checked before any stage runs (run), or alone (check)
    Case(
        "labels-without-behavior-run",
        lambda r: ["run", labels(r, pd.DataFrame({"video_id": "v", "frame": [1, 2]}))],
        r"labels\.parquet: labels has no column 'behavior'",
        after=_no_stage_ran,
    ),
    Case(
        "labels-without-behavior-check",
        lambda r: ["check", labels(r, pd.DataFrame({"video_id": "v", "frame": [1, 2]}))],
        r"labels\.parquet: labels has no column 'behavior'",
    ),
    Case(
        "check-of-a-good-project",
        lambda r: ["check", labels(r)],
        r"project\.yaml: ok: 1 video\(s\), 1 side-input file\(s\) checked, 0 warning\(s\)",
        kind="stdout",
        code=0,
    ),
    # 9. one-line errors instead of tracebacks
    Case(
        "labels-with-string-frames",
        lambda r: [
            "run",
            labels(r, pd.DataFrame({"video_id": "v", "frame": ["one", "two"], "behavior": "a"})),
        ],
        r"labels\.parquet: labels column 'frame' holds text values \(e\.g\. 'one'\)",
        after=_no_stage_ran,
    ),
    Case(
        "keypoints-without-y",
        lambda r: ["run", keypoints(r, y=None)],
        r"kp\.parquet: keypoints_gt has no column 'y'",
        after=_no_stage_ran,
    ),
    Case(
        "keypoints-with-string-x",
        lambda r: ["run", keypoints(r, x=["left"] * (2 * N))],
        r"kp\.parquet: keypoints_gt column 'x' holds text values \(e\.g\. 'left'\)",
        after=_no_stage_ran,
    ),
    Case(
        "workdir-is-a-file",
        lambda r: ((r / "work").write_text("x"), ["run", project(r)])[1],
        r"project\.yaml: workdir: .*/work exists and is not a folder",
    ),
    Case(
        "binary-project-file",
        lambda r: raw(r, b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "run"),
        r"project\.yaml: not a text \(YAML\) file",
    ),
    # 10. smaller ones
    Case(
        "duplicate-yaml-key",
        lambda r: raw(r, "workdir: work\nagents: 2\nagents: 3\n" + VIDEO_V, "run"),
        r"project\.yaml: not valid YAML: key 'agents' appears twice \(lines 2 and 3\)",
    ),
    Case(
        "duplicate-key-in-a-video",
        lambda r: raw(r, "workdir: work\nvideos:\n  - {id: v, path: v, split: train, id: w}\n"),
        r"project\.yaml: not valid YAML: key 'id' appears twice",
    ),
    Case(
        "video-path-is-a-device",
        lambda r: raw(r, "workdir: work\nvideos:\n  - {id: v, path: /dev/zero, split: train}\n"),
        r"videos\[0\] \(id 'v'\)\.path: /dev/zero is neither a video file nor a frame folder",
    ),
    Case(
        "labels-path-is-a-device",
        lambda r: raw(
            r, "workdir: work\nvideos:\n  - {id: v, path: v, split: train, labels: /dev/zero}\n"
        ),
        r"videos\[0\] \(id 'v'\)\.labels: file /dev/zero is not a regular file",
    ),
    Case(
        "status-check-of-a-project-never-run",
        lambda r: ["status", project(r), "--check"],
        r"segment +v +missing",
        kind="stdout",
        code=1,
    ),
    Case(
        "agents-fewer-than-the-animals",
        lambda r: ["run", synth(r, 1), "--until", "segment"],
        r"synth00: a typical frame has 2 separate foreground blobs, but the project has agents: 1",
        kind="warning",
    ),
    Case(
        "agents-more-than-the-animals",
        lambda r: ["run", synth(r, 1000), "--until", "segment"],
        r"synth00: at most \d foreground blob\(s\) in 95% of frames, but the project has "
        r"agents: 1000",
        kind="warning",
    ),
    Case(
        "two-frame-video",
        lambda r: ["run", folder(r, 2), "--until", "segment"],
        r"/f: the video is too short for method 'background' \(2 frame\(s\)",
    ),
    # 7. diagnostics of the evaluate stage that said the wrong thing
    Case(
        "ground-truth-past-the-video",
        lambda r: evaluate_with(r, _past_the_end),
        r"gt/v2\.parquet: 2 ground-truth frame\(s\) of video 'v2' \(400\.\.401\) lie beyond "
        r"its last frame 399: not scored",
        kind="warning",
    ),
    Case(
        "train-and-test-keypoint-names-differ",
        lambda r: evaluate_with(r, lambda df: df.assign(keypoint="snout_" + df.keypoint)),
        r"keypoint regression skipped: train and test ground truth share no keypoint name "
        r"\(train: \['nose', 'tail'\], test: \['snout_nose', 'snout_tail'\]\)",
        kind="warning",
    ),
    Case(
        "train-and-test-keypoint-names-differ-in-part",
        lambda r: evaluate_with(
            r, lambda df: df.assign(keypoint=df.keypoint.replace("nose", "snout"))
        ),
        r"keypoint names differ between train and test ground truth \(only train: \['nose'\]; "
        r"only test: \['snout'\]\): those points are not scored",
        kind="warning",
    ),
    Case(
        "test-ground-truth-all-nan",
        lambda r: evaluate_with(r, lambda df: df.assign(x=np.nan, y=np.nan)),
        r"keypoint regression skipped: the test ground truth \(.*gt/v2\.parquet\) has no "
        r"visible point",
        kind="warning",
    ),
]


def _run(command: list[str] | Callable[[], object]) -> int:
    """Run a row's command like the CLI does: 0, or 1 with one error line on stderr."""
    if isinstance(command, list):
        return main(command)
    try:
        command()
    except BkindError as exc:
        print(f"bkind: error: {exc}", file=sys.stderr)
        return 1
    return 0


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input(case: Case, tmp_path: Path, capsys, caplog) -> None:
    command = case.build(tmp_path)
    with caplog.at_level(logging.WARNING):
        code = _run(command)
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if case.kind == "error":
        assert code == 1, (out, err)
        # One line: the CLI's "bkind: error: ..." (or the import command's ERROR record).
        lines = [ln for ln in err.splitlines() if ln.startswith("bkind: error: ")]
        lines += [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
        assert len(lines) == 1, err
        assert "\n" not in lines[0] and re.search(case.expect, lines[0]), lines[0]
    elif case.kind == "warning":
        assert code == 0, err
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert any(re.search(case.expect, w) for w in warnings), warnings
    else:
        assert code == case.code, (out, err)
        assert re.search(case.expect, out), out
    if case.after is not None:
        assert case.after(tmp_path)


# ------------------------------------------------------------------ not errors, but promises


def test_frame_folder_is_read_in_the_order_of_the_numbers(tmp_path):
    """frame_2.png is frame 2 and frame_10.png frame 10 (text order would swap them)."""
    from pipeline.video import iter_frames, probe

    folder = tmp_path / "f"
    folder.mkdir()
    for i in range(1, 12):  # numbered from 1: the lowest number is frame 0
        cv2.imwrite(str(folder / f"frame_{i}.png"), np.full((8, 8), 20 * i, np.uint8))
    got = [int(img[0, 0]) for _, img in iter_frames(folder, gray=True)]
    assert got == [20 * i for i in range(1, 12)]
    assert probe(folder).n_frames == 11


def test_interrupted_run_leaves_no_temporaries_after_the_next_run(tmp_path):
    """Temporaries of a killed run (atomic writes, the segment spool) go with the next run."""
    from bkind.project import Runner, load_project
    from tests.conftest import write_project
    from tests.pipeline.toy_stages import COUNT, TOTAL

    stages = [COUNT, TOTAL]
    path = write_project(tmp_path)
    out = tmp_path / "work" / "count"
    out.mkdir(parents=True)
    left = [
        out / ".a.parquet.k2j4h5g6.tmp",  # an atomic write of video a's table
        out / ".a.ab12cd34.provisional",  # a spool of video a's table (as segment's masks)
        tmp_path / "work" / "total" / ".total.parquet.zz99yy88.tmp",  # the global stage's
    ]
    kept = out / ".ab.parquet.k2j4h5g6.tmp"  # video 'ab' (not in this project): not a's
    left[2].parent.mkdir(parents=True)
    for f in [*left, kept]:
        f.write_bytes(b"partial")
    Runner(load_project(path, stages=stages), stages=stages).run()
    assert not any(f.exists() for f in left)
    assert kept.exists()
    assert (out / "a.parquet").is_file()
