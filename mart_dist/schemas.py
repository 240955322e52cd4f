"""Versioned pyarrow schemas for every table, with validating readers and atomic writers.

Each table's schema lives here and only here. Files carry their table name and schema version
in the Parquet key-value metadata, so a reader can tell a foreign or outdated file from a
corrupt one and say which. Writers go through a temp file in the target directory and
``os.replace``, so a crash never leaves a half-written table under the final name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import InputError
from .records import from_row, to_row
from .storage import atomic_path

# Per episode: requests sent (retries included), tokens, and the success judge's calls and its
# disagreements with the verifier (said done / not done against the verifier's account).
_MLLM_USAGE = pa.struct(
    [
        pa.field(n, pa.int64(), nullable=False)
        for n in (
            "requests",
            "retries",
            "prompt_tokens",
            "completion_tokens",
            "judge_calls",
            "judge_false_positives",
            "judge_false_negatives",
        )
    ]
)

_META_TABLE = b"mart_dist.table"
_META_VERSION = b"mart_dist.version"


class SchemaError(InputError):
    """A file that is not a readable, current mart-dist table of the expected kind."""


@dataclass(frozen=True)
class TableSpec:
    name: str
    version: int
    schema: pa.Schema
    # upgrades[v]: turns a table of version v into version v + 1 (older files stay readable)
    upgrades: dict[int, Callable[[pa.Table], pa.Table]] = field(default_factory=dict)

    def with_metadata(self) -> pa.Schema:
        return self.schema.with_metadata({_META_TABLE: self.name.encode(), _META_VERSION: str(self.version).encode()})


_STEP = pa.struct(
    [
        pa.field("index", pa.int32(), nullable=False),
        pa.field("feedback", pa.string(), nullable=False),
        pa.field("action", pa.string(), nullable=False),
        pa.field("metadata", pa.string(), nullable=False),  # JSON: pose, visible objects, ...
        pa.field("image", pa.binary()),  # PNG bytes; null when images are not stored
    ]
)

_MILESTONE = pa.struct(
    [
        pa.field("description", pa.string(), nullable=False),
        pa.field("step_index", pa.int32(), nullable=False),
        pa.field("feedback", pa.string(), nullable=False),
        pa.field("actions", pa.string(), nullable=False),
        pa.field("kind", pa.string(), nullable=False),
        pa.field("metadata", pa.string(), nullable=False),
    ]
)

TABLES: dict[str, TableSpec] = {
    "tasks": TableSpec(
        "tasks",
        1,
        pa.schema(
            [
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("split", pa.string(), nullable=False),
                pa.field("env", pa.string(), nullable=False),
                pa.field("scene_id", pa.string(), nullable=False),
                pa.field("instruction", pa.string(), nullable=False),
                pa.field("subtasks", pa.list_(pa.string()), nullable=False),
                pa.field("family", pa.string(), nullable=False),
                pa.field("targets", pa.list_(pa.string()), nullable=False),
                pa.field("spec", pa.string(), nullable=False),
            ]
        ),
    ),
    "memory": TableSpec(
        "memory",
        1,
        pa.schema(
            [
                pa.field("traj_id", pa.string(), nullable=False),
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("split", pa.string(), nullable=False),
                pa.field("scene_id", pa.string(), nullable=False),
                pa.field("instruction", pa.string(), nullable=False),
                pa.field("source", pa.string(), nullable=False),
                pa.field("steps", pa.list_(_STEP), nullable=False),
                pa.field("n_steps", pa.int32(), nullable=False),
                pa.field("abstraction", pa.list_(_MILESTONE), nullable=False),
            ]
        ),
    ),
    "episodes": TableSpec(
        "episodes",
        3,
        pa.schema(
            [
                pa.field("episode_id", pa.string(), nullable=False),
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("subtask_index", pa.int32()),  # null: the whole task, sub-tasks in order
                pa.field("reference_id", pa.string()),  # null: no reference (the plain agent)
                pa.field("repeat", pa.int32(), nullable=False),
                pa.field("seed", pa.int64(), nullable=False),
                pa.field("status", pa.string(), nullable=False),  # success | failure | infra_error
                pa.field("success", pa.bool_(), nullable=False),
                pa.field("subtask_successes", pa.list_(pa.bool_()), nullable=False),
                pa.field("steps", pa.int32(), nullable=False),
                pa.field("subtask_steps", pa.list_(pa.int32())),  # steps spent on each sub-task reached (v2)
                pa.field("actions", pa.list_(pa.string()), nullable=False),
                pa.field("feedback", pa.list_(pa.string()), nullable=False),
                pa.field("start_image", pa.binary()),  # PNG of the first observation (the retriever's o_1)
                pa.field("images", pa.list_(pa.binary())),  # PNG per observation, behind a flag
                pa.field("policy", pa.string(), nullable=False),
                pa.field("env", pa.string(), nullable=False),
                pa.field("attempts", pa.int32(), nullable=False),
                pa.field("error", pa.string()),
                pa.field("wall_time_s", pa.float64(), nullable=False),
                pa.field("worker_id", pa.string(), nullable=False),
                pa.field("mllm", _MLLM_USAGE),  # v3; null for a policy that asks no model
            ]
        ),
        upgrades={
            1: lambda t: _insert_null(t, "subtask_steps", after="steps", type=pa.list_(pa.int32())),
            2: lambda t: _insert_null(t, "mllm", after="worker_id", type=_MLLM_USAGE),
        },
    ),
    "sr": TableSpec(
        "sr",
        1,
        pa.schema(
            [
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("reference_id", pa.string()),  # null: no reference
                pa.field("episodes", pa.int32(), nullable=False),  # valid (non-infra) episodes
                pa.field("successes", pa.int32(), nullable=False),
                pa.field("infra_errors", pa.int32(), nullable=False),
                pa.field("sr", pa.float64()),  # null when no valid episode is left
            ]
        ),
    ),
    "pairs": TableSpec(
        "pairs",
        1,
        pa.schema(
            [
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("chosen_id", pa.string(), nullable=False),
                pa.field("rejected_id", pa.string(), nullable=False),
                pa.field("sr_chosen", pa.float64(), nullable=False),
                pa.field("sr_rejected", pa.float64(), nullable=False),
                pa.field("margin", pa.float64(), nullable=False),
            ]
        ),
    ),
    "retrievals": TableSpec(
        "retrievals",
        2,  # v2: per memory protocol and repeat (each repeat's own o_1); null reference = abstain
        pa.schema(
            [
                pa.field("protocol", pa.string(), nullable=False),
                pa.field("method", pa.string(), nullable=False),
                pa.field("task_id", pa.string(), nullable=False),
                pa.field("repeat", pa.int32(), nullable=False),
                pa.field("reference_id", pa.string()),
                pa.field("rank", pa.int32(), nullable=False),  # 0 = the reference handed to the agent
                pa.field("score", pa.float64(), nullable=False),
            ]
        ),
    ),
    "memory_index": TableSpec(
        "memory_index",
        1,
        pa.schema(
            [pa.field(n, pa.string(), nullable=False) for n in ("traj_id", "task_id", "scene_id", "split")]
            + [
                pa.field("key", pa.int64(), nullable=False),  # FAISS ids are key * per_trajectory + j
                pa.field("centroids", pa.list_(pa.float32())),  # exact mode: (per_trajectory * dim); null under FAISS
            ]
        ),
    ),
    "results": TableSpec(
        "results",
        2,  # v2: one row per (memory protocol, method)
        pa.schema(
            [pa.field("protocol", pa.string(), nullable=False), pa.field("method", pa.string(), nullable=False)]
            + [pa.field(f"{m}{s}", pa.float64()) for m in ("sr", "sr_sub", "as", "as_sub") for s in ("", "_lo", "_hi")]
            + [pa.field(n, pa.int64(), nullable=False) for n in ("n_tasks", "n_episodes", "infra_errors")]
        ),
    ),
}


def spec(name: str) -> TableSpec:
    try:
        return TABLES[name]
    except KeyError:
        raise KeyError(f"unknown table '{name}'; known: {sorted(TABLES)}") from None


def to_arrow(name: str, rows: Iterable[dict[str, Any]]) -> pa.Table:
    """Build a table of kind ``name``; a missing field or wrong type raises :class:`SchemaError`."""
    s = spec(name)
    rows = list(rows)
    try:
        return pa.Table.from_pylist(rows, schema=s.with_metadata())
    except (pa.ArrowInvalid, pa.ArrowTypeError, KeyError, TypeError) as e:
        raise SchemaError(f"rows do not fit table '{name}' v{s.version}: {e}") from None


def write_table(name: str, rows: Iterable[dict[str, Any]] | pa.Table, path: str | Path) -> Path:
    """Validate and write atomically (temp file in the same directory, then rename)."""
    path = Path(path)
    table = rows if isinstance(rows, pa.Table) else to_arrow(name, rows)
    _check_schema(name, table.schema, str(path))
    table = table.replace_schema_metadata(spec(name).with_metadata().metadata)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def write_records(name: str, records: Iterable[Any], path: str | Path) -> Path:
    return write_table(name, (to_row(r) for r in records), path)


def write_batches(name: str, tables: Iterable[pa.Table], path: str | Path) -> int:
    """Write a table of kind ``name`` from ``tables`` (each its own row group) atomically, without
    holding the whole table: for tables too large for the driver. Returns the rows written."""
    path, rows = Path(path), 0
    schema = spec(name).with_metadata()
    with atomic_path(path) as tmp, pq.ParquetWriter(tmp, schema) as writer:
        for table in tables:
            _check_schema(name, table.schema, str(path))
            writer.write_table(table.replace_schema_metadata(schema.metadata))
            rows += len(table)
        if not rows:
            writer.write_table(to_arrow(name, []))
    return rows


def read_row_group(name: str, path: str | Path, group: int) -> pa.Table:
    """Row group ``group`` of one file, validated as :func:`read_table` validates a whole file."""
    path = Path(path)
    return _validated(name, path, lambda: pq.ParquetFile(path).read_row_group(group))


def read_table(name: str, path: str | Path) -> pa.Table:
    """Read one file, or every ``*.parquet`` shard of a directory, validating each."""
    path = Path(path)
    if path.is_dir():
        return pa.concat_tables([_read_one(name, p) for p in _shards(name, path)])
    return _read_one(name, path)


def _shards(name: str, directory: Path) -> list[Path]:
    shards = sorted(directory.glob("*.parquet"))
    if not shards:
        raise SchemaError(f"{directory}: directory holds no '{name}' shards (*.parquet)")
    return shards


def read_records(name: str, path: str | Path, cls: type) -> list[Any]:
    rows = read_table(name, path).to_pylist()
    try:
        return [from_row(cls, row) for row in rows]
    except (TypeError, ValueError, KeyError) as e:  # e.g. a status no episode can have
        raise SchemaError(f"{path}: a '{name}' row holds a value no {cls.__name__} can have: {type(e).__name__}: {e}") from None


def read_columns(name: str, path: str | Path, columns: list[str]) -> pa.Table:
    """Only ``columns`` of one file or of every shard of a directory (e.g. a memory's ids without its
    images), the whole schema checked."""
    path = Path(path)
    if path.is_dir():
        return pa.concat_tables([read_columns(name, p, columns) for p in _shards(name, path)])
    if not path.exists():
        raise SchemaError(f"{path}: no such file (expected a '{name}' table)")
    try:
        _check_schema(name, pq.read_schema(path), str(path))
        table = pq.read_table(path, columns=columns)
        table.validate(full=True)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise SchemaError(f"{path}: not a readable Parquet file ({type(e).__name__}: {e})") from None
    _check_nulls(name, table, str(path))
    return table


def _read_one(name: str, path: Path) -> pa.Table:
    if not path.exists():
        raise SchemaError(f"{path}: no such file (expected a '{name}' table)")
    return _validated(name, path, lambda: pq.read_table(path))


def _validated(name: str, path: Path, read: Callable[[], pa.Table]) -> pa.Table:
    """``read()``'s table, validated and brought up to the current version of table ``name``."""
    try:
        table = read()
        table.validate(full=True)  # e.g. a string that is not UTF-8 after a flipped byte
        table = _upgrade(name, table)
    except (pa.ArrowException, OSError, ValueError) as e:  # truncated, corrupt, or its metadata garbled
        raise SchemaError(f"{path}: not a readable Parquet file ({type(e).__name__}: {e})") from None
    _check_schema(name, table.schema, str(path))
    _check_nulls(name, table, str(path))
    return table


def _upgrade(name: str, table: pa.Table) -> pa.Table:
    """Bring a file written by an older schema version up to the current one (in memory)."""
    s = spec(name)
    meta = table.schema.metadata or {}
    if meta.get(_META_TABLE, b"").decode() != name or _META_VERSION not in meta:
        return table
    version = int(meta[_META_VERSION])
    while version < s.version and version in s.upgrades:
        table = s.upgrades[version](table)
        version += 1
    return table.replace_schema_metadata({**meta, _META_VERSION: str(version).encode()})


def _insert_null(table: pa.Table, column: str, after: str, type: pa.DataType) -> pa.Table:
    return table.add_column(table.schema.get_field_index(after) + 1, pa.field(column, type), pa.nulls(len(table), type))


def _check_schema(name: str, schema: pa.Schema, where: str) -> None:
    s = spec(name)
    meta = schema.metadata or {}
    found = meta.get(_META_TABLE)
    if found is not None and found != name.encode():
        raise SchemaError(f"{where}: holds table {found.decode(errors='replace')!r}, expected '{name}'")
    version = meta.get(_META_VERSION)
    if version is not None and version != str(s.version).encode():
        shown = version.decode(errors="replace")
        raise SchemaError(f"{where}: table '{name}' has schema version {shown!r}, this code reads v{s.version}")
    if found is None and version is None and not _same_fields(schema, s.schema):
        raise SchemaError(f"{where}: not a mart-dist '{name}' table (no mart_dist metadata)")
    if not _same_fields(schema, s.schema):
        expected = {f.name: str(f.type) for f in s.schema}
        got = {f.name: str(f.type) for f in schema}
        diff = {
            k: (expected.get(k, "<absent>"), got.get(k, "<absent>"))
            for k in expected.keys() | got.keys()
            if expected.get(k) != got.get(k)
        }
        raise SchemaError(f"{where}: fields differ from '{name}' v{s.version} (expected, found): {diff}")


def _check_nulls(name: str, table: pa.Table, where: str) -> None:
    """Nulls only where the schema allows them (Parquet keeps them wherever they were written)."""
    for f in spec(name).schema:
        if f.name not in table.column_names:  # read_columns: a subset
            continue
        for chunk in table.column(f.name).chunks:
            bad = _null_path(f, chunk)
            if bad:
                raise SchemaError(f"{where}: '{name}' column {bad} holds nulls, which its schema does not allow")


def _null_path(f: pa.Field, array: pa.Array) -> str | None:
    if not f.nullable and array.null_count:
        return f.name
    if pa.types.is_struct(f.type):
        for i, child in enumerate(f.type):
            bad = _null_path(child, array.field(i).filter(array.is_valid()))
            if bad:
                return f"{f.name}.{bad}"
    if pa.types.is_list(f.type) or pa.types.is_large_list(f.type):
        return _null_path(f.type.value_field.with_name(f"{f.name}[]"), array.flatten())
    return None


def _same_fields(a: pa.Schema, b: pa.Schema) -> bool:
    return [(f.name, f.type) for f in a] == [(f.name, f.type) for f in b]
