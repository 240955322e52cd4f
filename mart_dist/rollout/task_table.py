"""A split's tasks table, read a row group at a time.

The rollout pool ships each batch's tasks with the batch, so the driver needs every task's id and
subtask count (tens of bytes a task) but the rows of only the batches in flight. At 100,000 tasks
the whole table as :class:`~mart_dist.records.Task` objects took 0.7 GB of driver memory, and a
copy of it in the object store for the actors; build-memory writes it in groups of
:data:`TASKS_PER_GROUP` rows.
"""

from __future__ import annotations

import bisect
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import schemas
from ..records import Task, from_row, to_row

TASKS_PER_GROUP = 1024


class TaskTable:
    def __init__(self, path: Path):
        self.path = Path(path)
        cols = schemas.read_columns("tasks", self.path, ["task_id", "subtasks"])
        self.ids: list[str] = cols.column("task_id").to_pylist()
        self.n_subtasks = dict(zip(self.ids, pc.list_value_length(cols.column("subtasks")).to_pylist()))
        self._row = {task_id: i for i, task_id in enumerate(self.ids)}
        meta = pq.ParquetFile(self.path).metadata
        self._starts = [0, *np.cumsum([meta.row_group(g).num_rows for g in range(meta.num_row_groups)]).tolist()]
        self._group: tuple[int, pa.Table] | None = None  # the last group read: batches come in table order

    def __len__(self) -> int:
        return len(self.ids)

    def all(self) -> list[Task]:
        return schemas.read_records("tasks", self.path, Task)

    def take(self, task_ids: list[str]) -> list[Task]:
        """The tasks of ``task_ids``, in that order; reads only the row groups that hold them."""
        out = []
        for task_id in task_ids:
            row = self._row[task_id]
            group = bisect.bisect_right(self._starts, row) - 1
            out.append(from_row(Task, self._read(group).slice(row - self._starts[group], 1).to_pylist()[0]))
        return out

    def _read(self, group: int) -> pa.Table:
        if self._group is None or self._group[0] != group:
            self._group = None
            pa.default_memory_pool().release_unused()  # Arrow keeps freed pages otherwise
            self._group = (group, schemas.read_row_group("tasks", self.path, group))
        return self._group[1]


def task_groups(tasks, rows: int = TASKS_PER_GROUP):
    """Arrow tables of ``rows`` tasks each from an iterable of task lists (e.g. one per scene):
    what :func:`~mart_dist.schemas.write_batches` writes as the tasks table's row groups."""
    chunk: list[Task] = []
    for scene in tasks:
        chunk.extend(scene)
        while len(chunk) >= rows:
            yield schemas.to_arrow("tasks", [to_row(t) for t in chunk[:rows]])
            chunk = chunk[rows:]
    if chunk:
        yield schemas.to_arrow("tasks", [to_row(t) for t in chunk])
