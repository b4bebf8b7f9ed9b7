"""Artifact store: atomic writes, schema-checked Parquet, content hashes and manifests.

Every file is written to a temporary name in the same folder and moved into place with
``os.replace``, which is atomic on POSIX file systems: a reader (or a run killed with SIGKILL
half-way) sees either the old complete file or the new complete file, never a partial one.
The manifest of a stage is written last and is the commit marker of its outputs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import BkindError

MANIFEST_SCHEMA_VERSION = 1
_HASH_CHUNK = 1 << 20


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates files readable by the owner only; artifacts get the usual umask-based mode.
_FILE_MODE = 0o666 & ~_current_umask()


class ArtifactError(BkindError):
    """An artifact is missing, unreadable or does not match its declared schema."""


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it onto ``path`` if the block succeeds.

    On any exception (or if the process dies) the temporary file is removed or left under a
    name no reader looks at, and ``path`` keeps its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, _FILE_MODE)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def canonical_json(obj: Any) -> str:
    """A stable JSON text of ``obj`` (sorted keys, no whitespace), for hashing parameters."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def hash_text(text: str) -> str:
    """Hex BLAKE2b digest of a string."""
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def hash_file(path: str | Path) -> str:
    """Hex BLAKE2b digest of a file's bytes, read in chunks (constant memory)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def file_stat(path: Path) -> tuple[int, int]:
    """``(size, mtime_ns)`` of a file: the fast-path key of the hash cache."""
    st = path.stat()
    return st.st_size, st.st_mtime_ns


class HashCache:
    """Content hashes of large input files, with a size + mtime fast path.

    The cache lives in one JSON file in the work directory. A file whose size and
    modification time are unchanged is not read again; any change triggers a full content
    hash. With ``verify``, every file is read again once per process whatever its size and
    mtime say (bytes changed in place with the mtime restored are found that way only). The
    cache is rewritten atomically, so concurrent runs may lose an entry (which only costs a
    re-hash) but never corrupt it.
    """

    def __init__(self, path: Path, verify: bool = False):
        self.path = path
        self.verify = verify
        self._entries: dict[str, list] = {}
        self._hashed: set[str] = set()  # read in this process: no need to verify again
        self._dirty = False
        if path.is_file():
            try:
                self._entries = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                self._entries = {}

    def hash(self, path: Path) -> str:
        """Content hash of a file or, for a frame folder, of its file names and contents."""
        path = Path(path).resolve()
        if path.is_dir():
            return hash_text(
                canonical_json(
                    [(p.name, self.hash(p)) for p in sorted(path.iterdir()) if p.is_file()]
                )
            )
        size, mtime = file_stat(path)
        key = str(path)
        entry = self._entries.get(key)
        if entry and entry[0] == size and entry[1] == mtime:
            if not self.verify or key in self._hashed:
                return entry[2]
        digest = hash_file(path)
        self._hashed.add(key)
        if entry != [size, mtime, digest]:
            self._entries[key] = [size, mtime, digest]
            self._dirty = True
        return digest

    def save(self) -> None:
        """Persist new entries (merging with what another process may have written)."""
        if not self._dirty:
            return
        merged = {}
        if self.path.is_file():
            with contextlib.suppress(OSError, json.JSONDecodeError):
                merged = json.loads(self.path.read_text())
        merged.update(self._entries)
        atomic_write_json(self.path, merged)
        self._dirty = False


# ---------------------------------------------------------------- Parquet with schemas


@dataclass(frozen=True)
class TableSpec:
    """The required columns of a Parquet artifact, and the dtype of any extra column."""

    schema: pa.Schema
    extra_columns: pa.DataType | None = None


def check_schema(table: pa.Table, spec: TableSpec, path: Path) -> None:
    """Raise :class:`ArtifactError` naming ``path`` and the column if ``table`` breaks ``spec``."""
    names = set(table.schema.names)
    for f in spec.schema:
        if f.name not in names:
            raise ArtifactError(f"{path}: missing column {f.name!r} (expected {f.type})")
        actual = table.schema.field(f.name).type
        if actual != f.type:
            raise ArtifactError(f"{path}: column {f.name!r} has type {actual}, expected {f.type}")
    required = set(spec.schema.names)
    for f in table.schema:
        if f.name in required:
            continue
        if spec.extra_columns is None:
            raise ArtifactError(f"{path}: unexpected column {f.name!r}")
        if f.type != spec.extra_columns:
            raise ArtifactError(
                f"{path}: column {f.name!r} has type {f.type}, expected {spec.extra_columns}"
            )


def conform(table: pa.Table | Any, spec: TableSpec) -> pa.Table:
    """Convert a pandas DataFrame to Arrow with the declared dtypes where they are castable."""
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    fields = []
    for f in table.schema:
        if f.name in spec.schema.names:
            fields.append(pa.field(f.name, spec.schema.field(f.name).type))
        elif spec.extra_columns is not None:
            fields.append(pa.field(f.name, spec.extra_columns))
        else:
            fields.append(f)
    target = pa.schema(fields)
    if target.equals(table.schema):
        return table.replace_schema_metadata(None)
    try:
        return table.cast(target)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return table  # check_schema then names the offending column


ROW_GROUP_ROWS = 65_536
"""Rows per row group of an artifact (:func:`write_table`, :class:`TableWriter`)."""

ROW_GROUP_BYTES = 4 * 2**20
"""...or fewer, once the gathered rows hold this many bytes (label maps of large frames): the
writer holds up to twice this while it gathers and concatenates a group."""


def write_table(path: str | Path, table: pa.Table | Any, spec: TableSpec) -> Path:
    """Check ``table`` against ``spec`` and write it to ``path`` atomically."""
    path = Path(path)
    table = conform(table, spec)
    check_schema(table, spec, path)
    # Row groups as TableWriter makes them: a reader of a few frames at a time (a stage that
    # streams) decodes a whole row group, and pyarrow's default is a million rows.
    rows = ROW_GROUP_ROWS
    if table.nbytes > ROW_GROUP_BYTES:
        rows = min(rows, max(1, table.num_rows * ROW_GROUP_BYTES // table.nbytes))
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, row_group_size=rows)
    return path


def read_table(path: str | Path, spec: TableSpec | None = None) -> pa.Table:
    """Read a Parquet artifact, naming the file if it is missing, corrupt or off-schema."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: artifact does not exist")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"{path}: not a readable Parquet file ({exc})") from exc
    if spec is not None:
        check_schema(table, spec, path)
    return table


def iter_tables(
    path: str | Path,
    spec: TableSpec | None = None,
    columns: list[str] | None = None,
    batch_rows: int = 65_536,
) -> Iterator[pa.Table]:
    """Read a Parquet artifact in batches of at most ``batch_rows`` rows (bounded memory).

    The schema is checked once, from the file's metadata, before the first batch, with the
    same errors as :func:`read_table`; ``columns`` reads only those columns (each must exist).
    Batches keep the file's row order. The file is opened and checked when this is called,
    so a missing or off-schema file fails here, not at the first batch. Memory is a batch and
    the row group it comes from (a file written in one row group is decoded whole): the file
    is read without Arrow's pre-buffering, which would read several row groups ahead (307
    against 60 MB for a 108,000-frame features table of 431 columns in 4,096-row groups).
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: artifact does not exist")
    try:
        # pre_buffer (pyarrow's default) would read several row groups' columns ahead.
        file = pq.ParquetFile(path, pre_buffer=False)
        schema = file.schema_arrow
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"{path}: not a readable Parquet file ({exc})") from exc
    if spec is not None:
        check_schema(schema.empty_table(), spec, path)
    for name in columns or ():
        if name not in schema.names:
            raise ArtifactError(f"{path}: missing column {name!r}")
    return _batches(file, path, columns, batch_rows)


def _batches(
    file: pq.ParquetFile, path: Path, columns: list[str] | None, batch_rows: int
) -> Iterator[pa.Table]:
    try:
        for batch in file.iter_batches(batch_size=batch_rows, columns=columns):
            yield pa.Table.from_batches([batch])
    except (pa.ArrowException, OSError) as exc:
        raise ArtifactError(f"{path}: not a readable Parquet file ({exc})") from exc


class TableWriter:
    """Write a Parquet artifact in row groups (bounded memory), committed atomically on close.

    Batches are gathered up to ``row_group_rows`` rows or ``row_group_bytes`` bytes per row
    group: a stage that writes a few frames at a time would otherwise leave thousands of
    tiny row groups, whose index alone costs a reader tens of megabytes to open (74 MB for
    the heatmaps of a one-hour video written 16 frames a group). The temporary file is
    created with the first batch, so a writer that is never used leaves nothing behind.
    """

    def __init__(
        self,
        path: Path,
        spec: TableSpec,
        row_group_rows: int = ROW_GROUP_ROWS,
        row_group_bytes: int = ROW_GROUP_BYTES,
    ):
        self.path = path
        self.spec = spec
        self.row_group_rows, self.row_group_bytes = row_group_rows, row_group_bytes
        self._ctx = None
        self._tmp: Path | None = None
        self._writer: pq.ParquetWriter | None = None
        self._pending: list[pa.Table] = []
        self._pending_rows = self._pending_bytes = 0
        self.rows = 0

    def write(self, table: pa.Table | Any) -> None:
        """Append one batch of rows."""
        table = conform(table, self.spec)
        check_schema(table, self.spec, self.path)
        if self._writer is None:
            self._ctx = atomic_path(self.path)
            self._tmp = self._ctx.__enter__()
            self._writer = pq.ParquetWriter(self._tmp, table.schema)
        elif not table.schema.equals(self._writer.schema):
            raise ArtifactError(f"{self.path}: row batch schema differs from the first batch")
        self._pending.append(table)
        self._pending_rows += table.num_rows
        self._pending_bytes += table.nbytes
        self.rows += table.num_rows
        if self._pending_rows >= self.row_group_rows or self._pending_bytes >= self.row_group_bytes:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            # One large batch is split too (a row group per row_group_rows).
            self._writer.write_table(
                pa.concat_tables(self._pending), row_group_size=self.row_group_rows
            )
        self._pending, self._pending_rows, self._pending_bytes = [], 0, 0

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._writer is None:
            if exc_type is None:
                raise ArtifactError(f"{self.path}: no rows were written")
            return
        if exc_type is None:
            self._flush()
        self._writer.close()
        self._ctx.__exit__(exc_type, exc, tb)


# ---------------------------------------------------------------- manifests


def manifest_file(stage_dir: Path, video: str | None) -> Path:
    """Where a stage's manifest lies in its folder: per video, or one for a global stage."""
    return Path(stage_dir) / (f"{video}.manifest.json" if video is not None else "manifest.json")


def read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest at ``path``, or ``None`` when it is missing or unreadable."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def output_record(path: Path, base: Path) -> dict[str, Any]:
    """The manifest entry of one output file: relative path, hash, size, mtime, rows."""
    size, mtime = file_stat(path)
    rec: dict[str, Any] = {
        "path": str(path.relative_to(base)),
        "hash": hash_file(path),
        "size": size,
        "mtime_ns": mtime,
    }
    if path.suffix == ".parquet":
        rec["rows"] = pq.ParquetFile(path).metadata.num_rows
    return rec


def current_hash(rec: dict[str, Any], base: Path, verify: bool = False) -> str | None:
    """Hash of a recorded output as it is on disk now (``None`` if the file is gone).

    Uses the recorded hash when size and mtime are unchanged (fast path) and re-hashes
    the bytes otherwise, or always with ``verify``. A copied work directory (other mtimes,
    same bytes) is re-hashed and found unchanged.
    """
    path = base / rec["path"]
    if not path.is_file():
        return None
    size, mtime = file_stat(path)
    if not verify and size == rec.get("size") and mtime == rec.get("mtime_ns"):
        return rec["hash"]
    return hash_file(path)
