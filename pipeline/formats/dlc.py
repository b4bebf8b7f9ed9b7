"""DeepLabCut pose tables: multi-animal (and single-animal) ``.h5`` and ``.csv``, read and write.

DeepLabCut stores poses as a pandas DataFrame with one row per frame and MultiIndex columns
``scorer / individuals / bodyparts / coords`` (``coords`` = ``x``, ``y``, ``likelihood``);
single-animal projects have no ``individuals`` level. The ``.h5`` file is that DataFrame saved
by pandas (PyTables, key ``df_with_missing``, table format); the ``.csv`` has the column levels
as header rows, each starting with its level name::

    scorer,DLC_resnet50_...,DLC_resnet50_...,...
    individuals,mouse1,mouse1,...
    bodyparts,snout,snout,...
    coords,x,y,likelihood,...
    0,412.3,220.1,0.98,...

The ``.h5`` files are read and written with PyTables (``tables``, a dependency of bkind-multi);
the ``.csv`` needs nothing more than pandas. The row index is the frame number for analysis outputs; for labelled
data (``CollectedData_*``) it is the image path, or (DeepLabCut >= 2.2, in both the ``.h5`` and
the ``.csv``, where the header cells above them are empty) three index columns
``labeled-data, <video>, <image name>``; the frame is the last run of digits of the image name
(``img0042.png`` -> 42).

Individuals are agents 1..N in column order. The ``single`` individual of multi-animal
projects (body parts that exist once per video, not per animal) is not an animal and is left
out. Missing points are NaN (DeepLabCut's own convention); ``likelihood`` is the score.
"""

from __future__ import annotations

import csv
import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import MissingDependencyError
from pipeline.formats.importing import import_pose, pose_split, require_file, unique_names
from pipeline.formats.pose import FormatError, Pose
from pipeline.store import atomic_path

if TYPE_CHECKING:
    import argparse

log = logging.getLogger(__name__)

TABLES_MISSING = (
    "reading or writing DeepLabCut .h5 files needs PyTables, a dependency of bkind-multi that "
    "this environment lacks: pip install tables (or reinstall: pip install -e .); "
    "or use the .csv format (dlc-csv) instead"
)
LEVELS = ("scorer", "individuals", "bodyparts", "coords")
SCORER = "bkind-multi"
H5_KEY = "df_with_missing"
_DIGITS = re.compile(r"(\d+)(?!.*\d)")


def _read_frame(path: Path):
    import pandas as pd

    if path.suffix.lower() in (".h5", ".hdf5", ".hdf"):
        try:
            import tables  # noqa: F401
        except ImportError as exc:
            raise MissingDependencyError(TABLES_MISSING) from exc
        try:
            return pd.read_hdf(path)
        except (ValueError, KeyError, OSError, TypeError) as exc:
            raise FormatError(f"{path}: not a DeepLabCut pandas HDF5 file ({exc})") from exc
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            rows = [next(reader, None) or [""] for _ in range(4)]
        first = [r[0].strip().lower() for r in rows]
        # DeepLabCut >= 2.2 labelled data has three index columns (labeled-data, video, image
        # name): their header cells are empty after the level name.
        n_index = 1
        while n_index < len(rows[0]) and not rows[0][n_index].strip():
            n_index += 1
        n_header = 0
        while n_header < len(first) and first[n_header] in LEVELS:
            n_header += 1
        if n_header < 3:
            raise FormatError(
                f"{path}: expected header rows scorer, (individuals,) bodyparts, coords; "
                f"found first cells {first}"
            )
        try:
            return pd.read_csv(path, header=list(range(n_header)), index_col=list(range(n_index)))
        except (ValueError, pd.errors.ParserError) as exc:
            raise FormatError(f"{path}: unreadable DeepLabCut csv ({exc})") from exc
    raise FormatError(f"{path}: expected a DeepLabCut .h5 or .csv file")


def _frame_numbers(index, path: Path) -> np.ndarray:
    import pandas as pd

    if isinstance(index, pd.MultiIndex):
        index = index.get_level_values(-1)
    if pd.api.types.is_integer_dtype(index.dtype):
        return index.to_numpy().astype(np.int64)
    out = []
    for v in index:
        m = _DIGITS.search(Path(str(v)).name)
        if m is None:
            raise FormatError(
                f"{path}: row {v!r} is neither a frame number nor an image name with one"
            )
        out.append(int(m.group(1)))
    return np.asarray(out, dtype=np.int64)


def read_dlc(path: str | Path) -> Pose:
    """Read a DeepLabCut ``.h5`` or ``.csv`` pose table (layout in the module docstring)."""
    path = require_file(path, "DeepLabCut file")
    df = _read_frame(path)
    cols = df.columns
    names = [str(n).lower() if n is not None else None for n in cols.names]
    if cols.nlevels == 3 and names in (["scorer", "bodyparts", "coords"], [None, None, None]):
        import pandas as pd

        df.columns = pd.MultiIndex.from_tuples(
            [(s, "animal", b, c) for s, b, c in cols], names=list(LEVELS)
        )
    elif cols.nlevels != 4 or names not in (list(LEVELS), [None] * 4):
        raise FormatError(
            f"{path}: columns have levels {cols.names}; expected scorer, individuals, bodyparts, coords"
        )
    else:
        df.columns = df.columns.set_names(list(LEVELS))
    scorers = list(dict.fromkeys(df.columns.get_level_values(0)))
    if len(scorers) > 1:
        log.warning("%s: %d scorers; reading %s", path, len(scorers), scorers[0])
    df = df[scorers[0]]
    individuals = [i for i in dict.fromkeys(df.columns.get_level_values(0)) if i != "single"]
    if len(individuals) < len(set(df.columns.get_level_values(0))):
        log.info("%s: the 'single' (per-video) body parts are not an animal; left out", path)
    if not individuals:
        raise FormatError(f"{path}: no individuals")
    first = df[individuals[0]].columns
    # pandas renames a repeated csv column 'x' to 'x.1': count those as the same coordinate.
    bodyparts = unique_names(
        [bp for bp, coord in first if str(coord).split(".")[0] == "x"], "body part", path
    )
    frames = _frame_numbers(df.index, path)
    xy = np.full((len(frames), len(individuals), len(bodyparts), 2), np.nan)
    scores = np.full(xy.shape[:3], np.nan)
    for a, ind in enumerate(individuals):
        for k, bp in enumerate(bodyparts):
            for c, coord in enumerate(("x", "y")):
                if (ind, bp, coord) not in df.columns:
                    raise FormatError(f"{path}: missing column {(scorers[0], ind, bp, coord)}")
                xy[:, a, k, c] = df[(ind, bp, coord)].to_numpy(dtype=np.float64)
            if (ind, bp, "likelihood") in df.columns:
                scores[:, a, k] = df[(ind, bp, "likelihood")].to_numpy(dtype=np.float64)
    order = np.argsort(frames, kind="stable")
    return Pose(xy[order], bodyparts, individuals, frames[order], scores[order])


def pose_to_frame(pose: Pose, scorer: str = SCORER):
    """``pose`` as a DeepLabCut DataFrame (rows = frames ``0..max``, likelihood = score)."""
    import pandas as pd

    pose = pose.dense_frames()
    scores = (
        pose.scores
        if pose.scores is not None
        else np.where(np.isfinite(pose.xy).all(-1), 1.0, np.nan)
    )
    values = np.concatenate([pose.xy, scores[..., None]], axis=-1)  # (frames, agents, kp, 3)
    columns = pd.MultiIndex.from_product(
        [[scorer], pose.agent_names, pose.keypoint_names, ["x", "y", "likelihood"]],
        names=list(LEVELS),
    )
    return pd.DataFrame(
        values.reshape(pose.n_frames, -1), index=pd.RangeIndex(pose.n_frames), columns=columns
    )


def write_dlc(path: str | Path, pose: Pose, scorer: str = SCORER) -> Path:
    """Write ``pose`` as a DeepLabCut ``.h5`` or ``.csv`` (by suffix), atomically."""
    path = Path(path)
    df = pose_to_frame(pose, scorer)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        with atomic_path(path) as tmp:
            # NaN, not an empty cell: pandas reads a first data row with only its index filled
            # in (a frame without points, e.g. before a frame range) as the index's name row.
            df.to_csv(tmp, na_rep="NaN")
    elif suffix in (".h5", ".hdf5"):
        try:
            import tables  # noqa: F401
        except ImportError as exc:
            raise MissingDependencyError(TABLES_MISSING) from exc
        with atomic_path(path) as tmp:
            df.to_hdf(tmp, key=H5_KEY, format="table", mode="w")
    else:
        raise FormatError(f"{path}: DeepLabCut files end in .h5 or .csv")
    return path


def import_dlc(
    src: str | Path,
    video: str | Path,
    out_dir: str | Path,
    video_id: str | None = None,
    split: str = "train",
    stages: dict | None = None,
    test_fraction: float | None = None,
) -> Path:
    """Import a DeepLabCut file's keypoints as the ground truth of one video of a project.

    Parameters
    ----------
    src
        DeepLabCut ``.h5`` or ``.csv``.
    video
        The video (or frame folder) the keypoints belong to.
    out_dir
        Project folder (created, or merged into when it has a ``project.yaml``).
    video_id
        Id of the video (default: the sanitised video file stem).
    split
        ``train`` or ``test``.
    stages
        Stage settings for a new project.
    test_fraction
        Cut the video into a train and a test part (see
        :func:`pipeline.formats.importing.import_pose`).

    Returns
    -------
    Path
        The ``project.yaml``.
    """
    pose = read_dlc(src)
    return import_pose(
        pose,
        Path(src),
        video,
        out_dir,
        video_id,
        split,
        stages,
        "DeepLabCut",
        test_fraction=test_fraction,
    )


def run_import(args: argparse.Namespace) -> Path:
    """``bkind import dlc`` (:data:`pipeline.formats.IMPORTS`): :func:`import_dlc`."""
    return import_dlc(
        args.src,
        args.video,
        args.out,
        args.video_id,
        pose_split(args),
        test_fraction=args.test_fraction,
    )
