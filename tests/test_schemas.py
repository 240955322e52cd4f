import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mart_dist import schemas
from mart_dist.records import Milestone, Step, Task, Trajectory
from mart_dist.schemas import SchemaError


def _traj():
    steps = [
        Step(0, "You see: red ball 1 (2 ahead).", "MoveAhead", '{"agent": {"x": 1, "y": 1, "dir": 0}}', b"\x89PNG..."),
        Step(1, "Last action 'MoveAhead' succeeded.", "", "{}", None),
    ]
    return Trajectory(
        "t1-bot",
        "t1",
        "test",
        "s1",
        "go to the red ball",
        "babyai_bot",
        steps,
        [Milestone("Start", 0, "fb", "MoveAhead", "start", "{}")],
    )


def test_round_trip_tasks_and_memory(tmp_path, smoke_benchmark):
    tasks = smoke_benchmark["test"]
    schemas.write_records("tasks", tasks, tmp_path / "tasks.parquet")
    assert schemas.read_records("tasks", tmp_path / "tasks.parquet", Task) == tasks
    traj = _traj()
    schemas.write_records("memory", [traj], tmp_path / "memory.parquet")
    back = schemas.read_records("memory", tmp_path / "memory.parquet", Trajectory)[0]
    assert back == traj and back.n_steps == 1 and back.steps[0].image == b"\x89PNG..."
    assert pq.read_table(tmp_path / "memory.parquet").column("n_steps").to_pylist() == [1]


def test_directory_of_shards(tmp_path, smoke_benchmark):
    tasks = smoke_benchmark["train"]
    schemas.write_records("tasks", tasks[:3], tmp_path / "d" / "a.parquet")
    schemas.write_records("tasks", tasks[3:], tmp_path / "d" / "b.parquet")
    assert schemas.read_table("tasks", tmp_path / "d").num_rows == len(tasks)


def test_corrupt_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "memory.parquet"
    bad.write_bytes(b"PAR1 this is not parquet at all")
    with pytest.raises(SchemaError, match=f"{bad}: not a readable Parquet file"):
        schemas.read_table("memory", bad)


def test_foreign_and_wrong_kind_files(tmp_path, smoke_benchmark):
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), foreign)
    with pytest.raises(SchemaError, match="not a mart-dist 'memory' table"):
        schemas.read_table("memory", foreign)
    tasks = tmp_path / "tasks.parquet"
    schemas.write_records("tasks", smoke_benchmark["test"], tasks)
    with pytest.raises(SchemaError, match="holds table 'tasks', expected 'memory'"):
        schemas.read_table("memory", tasks)


def test_rows_that_do_not_fit_are_refused_and_nothing_written(tmp_path):
    target = tmp_path / "tasks.parquet"
    with pytest.raises(SchemaError, match="rows do not fit table 'tasks'"):
        schemas.write_table("tasks", [{"task_id": 3}], target)
    assert not target.exists() and not list(tmp_path.iterdir())


def test_atomic_write_keeps_old_file_on_failure(tmp_path, smoke_benchmark, monkeypatch):
    target = tmp_path / "tasks.parquet"
    schemas.write_records("tasks", smoke_benchmark["test"], target)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", boom)
    with pytest.raises(OSError):
        schemas.write_records("tasks", smoke_benchmark["train"], target)
    assert schemas.read_table("tasks", target).num_rows == len(smoke_benchmark["test"])
    assert [p.name for p in tmp_path.iterdir()] == ["tasks.parquet"]
