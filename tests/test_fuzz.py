"""Malformed input of every kind, generated (hypothesis), not hand-picked.

- every job's shipped YAML, mutated (wrong types, unknown keys, out-of-range values, missing
  sections, garbage files, bad overrides): a config the job cannot run exits 2 naming the file,
  with nothing written; one it can run validates;
- every Parquet table, corrupted (truncated, bytes flipped, a column missing, another schema
  version or table name, nulls where none are allowed): a :class:`SchemaError` (exit 2) or,
  where the damage leaves a valid table, a table that passes every check;
- MLLM replies over HTTP from the FAKE endpoint of tests/fake_openai.py (empty, huge, not UTF-8,
  not JSON, JSON of another shape, text with no action or an unknown one), through the client and
  the MLLM policy on a real BabyAI episode: an episode whose bad answers are invalid steps, or an
  infrastructure error (``MllmUnavailable``).

Anything else raised is an unnamed crash: a bug. ``pytest --hypothesis-show-statistics`` prints
the cases tried per kind.
"""

import argparse
import contextlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import episode_record
from fake_openai import FakeEndpoint
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st

from mart_dist import schemas
from mart_dist.cli import JOBS, build_parser, log_folder, main
from mart_dist.config import ConfigError, load_config
from mart_dist.jobs.pipeline import PipelineConfig
from mart_dist.records import EpisodeRecord, Task, Trajectory

REPO = Path(__file__).resolve().parents[1]
# CI runs the same 200 cases a kind every time (derandomized); a campaign draws new ones:
# MART_FUZZ_CASES=1500 pytest tests/test_fuzz.py --hypothesis-show-statistics
CAMPAIGN = os.environ.get("MART_FUZZ_CASES")
CASES = settings(
    max_examples=int(CAMPAIGN or 200),
    derandomize=CAMPAIGN is None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
JOB_OF = {  # jobs/<prefix>*.yaml -> its job
    "build_memory": "build-memory",
    "collect_preferences": "collect-preferences",
    "evaluate": "evaluate",
    "pipeline": "pipeline",
    "pretrain_retriever": "pretrain-retriever",
    "pretrain_scene_encoder": "pretrain-scene-encoder",
    "reference_effect": "reference-effect",
    "sweep_retriever": "sweep-retriever",
    "train_retriever": "train-retriever",
}


def _flags() -> set[str]:
    """Every subcommand's flags that take no value (`--verbose`, `-h`, ...), as the parser has them."""
    (commands,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return {s for p in commands.choices.values() for a in p._actions if a.nargs == 0 for s in a.option_strings}


FLAGS = _flags()
CONFIGS = sorted((job, p) for p in (REPO / "jobs").glob("*.yaml") for prefix, job in JOB_OF.items() if p.stem.startswith(prefix))


def test_every_shipped_config_is_fuzzed_and_valid():
    assert {job for job, _ in CONFIGS} == set(JOB_OF.values()) and len(CONFIGS) >= 20
    for job, path in CONFIGS:
        cfg = load_config(path, _config_class(job))
        assert isinstance(log_folder(job, cfg), Path), path  # where its log goes


def _config_class(job: str):
    return PipelineConfig if job == "pipeline" else JOBS[job].config


def _paths(node, prefix=()):
    """Every key path of a parsed YAML mapping (sections and leaves)."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))


_junk = st.one_of(
    st.text(max_size=20),
    st.integers(-(10**15), 10**15),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.none(),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@st.composite
def mutated_configs(draw):
    """(job, the file's text, overrides): one of the shipped configs after one random mutation."""
    job, path = draw(st.sampled_from(CONFIGS))
    raw = yaml.safe_load(path.read_text()) or {}
    kind = draw(st.sampled_from(["set", "unknown_key", "delete", "section_to_value", "garbage_file", "override"]))
    event(f"mutation: {kind}")
    paths = list(_paths(raw))
    overrides: list[str] = []
    if kind == "garbage_file":
        return job, draw(st.text(max_size=200)), overrides
    if kind == "override":
        key = ".".join(draw(st.sampled_from(paths))) if paths and draw(st.booleans()) else draw(st.text(max_size=15))
        overrides = [draw(st.sampled_from([f"{key}={draw(st.text(max_size=15))}", key, f"{key}=", draw(st.text(max_size=15))]))]
        return job, yaml.safe_dump(raw), overrides
    if not paths:
        return job, yaml.safe_dump(raw), overrides
    where = draw(st.sampled_from(paths))
    parent = raw
    for k in where[:-1]:
        parent = parent[k]
    if kind == "set":
        parent[where[-1]] = draw(_junk)
    elif kind == "unknown_key":
        target = parent[where[-1]] if isinstance(parent[where[-1]], dict) else parent
        target[draw(st.text(min_size=1, max_size=12))] = draw(_junk)
    elif kind == "delete":
        del parent[where[-1]]
    else:
        parent[where[-1]] = draw(st.sampled_from([0, "x", [], None]))
    return job, yaml.safe_dump(raw), overrides


BUILD_MEMORY = (REPO / "jobs" / "build_memory.yaml").read_text()


@CASES
@given(case=mutated_configs())
@example(case=("build-memory", BUILD_MEMORY, ["-="]))  # found by a campaign: argparse exited (SystemExit) inside main()
@example(case=("build-memory", BUILD_MEMORY, ["--conf=x"]))  # an abbreviated flag is not --config
def test_a_mutated_config_exits_2_naming_the_file_or_validates(case):
    job, text, overrides = case
    assume(not FLAGS & set(overrides))  # a real flag (`--verbose`) would run the job
    root = Path(tempfile.mkdtemp(prefix="fuzz-"))
    cwd = os.getcwd()
    try:
        os.chdir(root)  # relative output dirs land here: nothing may appear
        path = root / "job.yaml"
        path.write_text(text)
        before = sorted(p.name for p in root.rglob("*"))
        try:
            load_config(path, _config_class(job), overrides)
            event("outcome: valid")
        except ConfigError as e:
            event("outcome: ConfigError, exit 2")
            assert str(path) in str(e)
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                assert main([job, "--config", str(path), *overrides]) == 2
            flag = any(o.startswith("-") for o in overrides)  # argparse reads it as an option: its usage error
            assert ("error: " in err.getvalue()) if flag else err.getvalue().startswith(f"error: {path}"), err.getvalue()
            assert sorted(p.name for p in root.rglob("*")) == before  # nothing written
    finally:
        os.chdir(cwd)
        shutil.rmtree(root)


@pytest.fixture(scope="module")
def tables(small_memory, tmp_path_factory):
    """One valid file of each table kind, with its record class (None: read as a table)."""
    from mart_dist.preferences import preference_pairs, sr_table

    root = tmp_path_factory.mktemp("tables")
    episodes = [episode_record("t", r, ok, repeat=i) for i, (r, ok) in enumerate([("a", True), ("b", False), (None, True)])]
    schemas.write_records("episodes", episodes, root / "episodes.parquet")
    srs = sr_table(episodes + [episode_record("t", "a", True, repeat=9)])
    schemas.write_table("sr", srs, root / "sr.parquet")
    schemas.write_table("pairs", preference_pairs(srs), root / "pairs.parquet")
    return {
        "memory": (small_memory / "memory" / "test.parquet", Trajectory),
        "tasks": (small_memory / "tasks" / "test.parquet", Task),
        "episodes": (root / "episodes.parquet", EpisodeRecord),
        "sr": (root / "sr.parquet", None),
        "pairs": (root / "pairs.parquet", None),
    }


def _structural(table: pa.Table, name: str, kind: str, draw) -> pa.Table:
    meta = dict(table.schema.metadata or {})
    if kind == "drop_column":
        return table.drop_columns([draw(st.sampled_from(table.column_names))])
    if kind == "version":
        meta[b"mart_dist.version"] = draw(st.sampled_from([b"0", b"99", b"x", b"\xff\xfe", b""]))
    elif kind == "table_name":
        others = [n.encode() for n in ("memory", "tasks", "episodes", "sr") if n != name]
        meta[b"mart_dist.table"] = draw(st.sampled_from([*others, b"\xff", b""]))
    elif kind == "nulls":  # in a column that allows none
        required = [f.name for f in schemas.spec(name).schema if not f.nullable]
        i = table.column_names.index(draw(st.sampled_from(required)))
        f = table.schema.field(i)
        column = pa.nulls(len(table), f.type)
        return table.set_column(i, f.with_nullable(True), column).replace_schema_metadata(meta)
    return table.replace_schema_metadata(meta)


@CASES
@given(data=st.data())
def test_a_corrupt_table_is_a_schema_error_never_a_crash(tables, data):
    draw = data.draw
    name = draw(st.sampled_from(["memory", "tasks", "episodes", "sr", "pairs"]))
    kind = draw(st.sampled_from(["truncate", "flip", "drop_column", "version", "table_name", "nulls"]))
    event(f"corruption: {kind}")
    path, cls = tables[name]
    data = path.read_bytes()
    if kind == "truncate":
        bad = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "flip":
        bad = bytearray(data)
        for i in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8)):
            bad[i] ^= draw(st.integers(1, 255))
        bad = bytes(bad)
    else:
        sink = pa.BufferOutputStream()
        pq.write_table(_structural(pq.read_table(path), name, kind, draw), sink)
        bad = sink.getvalue().to_pybytes()
    with tempfile.TemporaryDirectory() as d:
        target = Path(d) / f"{name}.parquet"
        target.write_bytes(bad)
        try:
            (schemas.read_records(name, target, cls) if cls else schemas.read_table(name, target))
        except schemas.SchemaError as e:
            event("outcome: SchemaError, exit 2")
            assert str(target) in str(e)
            return
    event("outcome: still a valid table")
    # read without an error: only a flip that left a valid table can get here
    assert kind == "flip", f"{kind} of '{name}' was read as valid"


def _containers(children):
    return st.lists(children) | st.dictionaries(st.text(max_size=5), children)


_replies = st.one_of(  # (HTTP status, body, what kind of reply)
    st.text(max_size=300).map(lambda t: (200, t, "any text")),  # no action or an unknown one, mostly
    st.sampled_from(["", "Action:", "Action: Fly to the moon", '{"action": "MoveAhead"}', "Action: MoveAhead"]).map(
        lambda t: (200, t, "near misses")
    ),
    st.integers(100_000, 2_000_000).map(lambda n: (200, "Action: " + "x" * n, "huge")),
    st.binary(max_size=300).map(lambda b: (200, b, "bytes")),  # a body that is not JSON, or not UTF-8
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.text(max_size=10),
        _containers,
        max_leaves=10,
    ).map(lambda j: (200, json.dumps({"choices": j}).encode(), "JSON of another shape")),
)


@pytest.fixture(scope="module")
def fake_endpoint():
    ep = FakeEndpoint(responder=lambda body: (200, "Action: MoveAhead"))  # each case sets its own
    yield ep
    ep.close()


@CASES
@given(reply=_replies)
def test_a_malformed_reply_is_an_invalid_step_or_an_infra_error(small_memory, fake_endpoint, reply):
    from mart_dist.agents.mllm import MllmUnavailable, action_from_answer
    from mart_dist.agents.mllm.openai_api import OpenAIChatClient
    from mart_dist.agents.mllm_policy import MllmPolicy
    from mart_dist.config import BenchmarkConfig, MllmConfig
    from mart_dist.envs import make_env
    from mart_dist.episode import run_episode
    from mart_dist.jobs.build_memory import env_kwargs

    event(f"reply: {reply[2]}")
    fake_endpoint.responder = lambda body: reply[:2]
    task = schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)[0]
    env = make_env("babyai", **env_kwargs(BenchmarkConfig()))
    cfg = MllmConfig(base_url=fake_endpoint.url, model="fake", api_key_env=None, max_retries=0)
    policy = MllmPolicy(OpenAIChatClient(cfg), env.action_templates())
    try:
        result = run_episode(env, policy, task, 1, 2)
    except MllmUnavailable:
        event("outcome: infra error (MllmUnavailable)")
        return  # the reply could not be read: an infrastructure error of the episode
    finally:
        env.close()
    assert result.actions  # the episode ran
    event(f"outcome: {'every step invalid' if result.invalid_actions == len(result.actions) else 'valid actions'}")
    if isinstance(reply[1], str) and action_from_answer(reply[1]) is None:
        assert result.invalid_actions == len(result.actions)  # no action in an answer: an invalid step each time


def test_a_job_over_a_corrupt_table_exits_2_and_writes_nothing(small_memory, tmp_path, capsys):
    memory = tmp_path / "memory"
    shutil.copytree(small_memory, memory)
    table = memory / "memory" / "train.parquet"
    table.write_bytes(table.read_bytes()[:-100])  # truncated, as by a full disk or a killed copy
    config = tmp_path / "collect.yaml"
    out = tmp_path / "collect"
    config.write_text(yaml.safe_dump({"memory_dir": str(memory), "output_dir": str(out), "mlflow": {"enabled": False}}))
    assert main(["collect-preferences", "--config", str(config)]) == 2
    assert f"error: {table}: not a readable Parquet file" in capsys.readouterr().err
    assert not out.exists() or not any(p for p in out.rglob("*") if "logs" not in p.parts)  # nothing but its log
