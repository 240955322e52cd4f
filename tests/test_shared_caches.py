"""Many pipelines at once on the caches they share (scene encoder, interaction on generated homes,
pretrained scorer): the drills of mart_dist/cache.py with whole pipelines in fresh processes.

Every drill runs the same small pipeline (the smoke preset on 4 + 1 homes plus an interaction
pretraining on 4 generated homes, no rounds, three methods), and compares with one run of it alone
on its own cold caches."""

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
METHODS = ["PA", "Scene encoder", "MART"]

pytestmark = pytest.mark.slow


def _config(root: Path, name: str, **more) -> Path:
    spec = importlib.util.spec_from_file_location("concurrent_pipelines", REPO / "bench" / "concurrent_pipelines.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = bench.interaction_smoke(homes=4)  # the bench's config (the reproduction), smaller
    cfg.update(output_dir=str(root / name), rounds=0)
    cfg["build_memory"]["benchmark"].update(train_scenes=4, test_scenes=1)
    cfg["evaluate"].update(repeats=1, methods=METHODS)
    for key, value in more.items():
        section, _, field = key.partition(".")
        if field:
            cfg.setdefault(section, {})[field] = value
        else:
            cfg[key] = value
    path = root / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg))
    return path


def _start(path: Path, **popen) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")}
    return subprocess.Popen(
        [sys.executable, "-m", "mart_dist", "pipeline", "--config", str(path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


def _results(root: Path, name: str) -> dict:
    return json.loads((root / name / "evaluation" / "results.json").read_text())


def _log(root: Path, name: str) -> str:
    return (root / name / "logs" / "pipeline.log").read_text()


def _entries(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("ENTRY.json"))


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """The drill pipeline alone, on its own cold caches: (results.json, seconds, its folder)."""
    root = tmp_path_factory.mktemp("alone")
    t0 = time.monotonic()
    job = _start(_config(root, "R"))
    out, err = job.communicate(timeout=900)
    assert job.returncode == 0, err[-3000:]
    return _results(root, "R"), time.monotonic() - t0, root


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tracking_server(root: Path) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    server = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("mlflow")),
            "server",
            "--backend-store-uri",
            f"sqlite:///{root / 'server.db'}",
            "--artifacts-destination",
            str(root / "served"),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    uri = f"http://127.0.0.1:{port}"
    from mlflow import MlflowClient

    deadline = time.monotonic() + 120
    while True:
        try:
            MlflowClient(uri).search_experiments()
            return server, uri
        except Exception:  # noqa: BLE001 - not up yet
            assert time.monotonic() < deadline and server.poll() is None, "the tracking server did not come up"
            time.sleep(1)


def _registrations(uri: str, root: Path, names: list[str]) -> dict[str, int]:
    """Each pipeline's registered version, checked against the store: the version's tag names the
    pipeline's own run, and that run links it."""
    from mlflow import MlflowClient

    client = MlflowClient(uri, registry_uri=uri)
    versions = {v.tags["pipeline_run_id"]: int(v.version) for v in client.search_model_versions("name='mart-scorer'")}
    linked = {}
    for name in names:
        run_id = (root / name / "mlflow_run_id.txt").read_text().strip()
        tag = client.get_run(run_id).data.tags["mart.registered_model"]
        assert tag == f"models:/mart-scorer/{versions[run_id]}", (name, tag)
        linked[name] = versions[run_id]
    return linked


def test_three_pipelines_at_once_build_each_cache_once_and_register_their_own_versions(alone, tmp_path):
    """Three pipelines started 1 s apart on cold shared caches (A and B tracking into a tracking
    server the test starts, C into its own sqlite store): all exit 0, every results.json equals
    the run alone's, each cache entry was built by one of them, and the server's registrations
    are versions 1 and 2, each linked from its own pipeline's run."""
    reference, alone_s, _ = alone
    root = tmp_path / "par"
    server, server_uri = _tracking_server(tmp_path)
    stores = {"A": {"mlflow.tracking_uri": server_uri}, "B": {"mlflow.tracking_uri": server_uri}, "C": {}}
    try:
        t0 = time.monotonic()
        jobs = {}
        for name, more in stores.items():
            jobs[name] = _start(_config(root, name, **more))
            time.sleep(1)
        outs = {name: job.communicate(timeout=1500) for name, job in jobs.items()}
        wall = time.monotonic() - t0
        for name, (_, err) in outs.items():  # for a failure's post-mortem
            (root / f"{name}.stderr").write_text(err)
        codes = {name: job.returncode for name, job in jobs.items()}
        assert codes == dict.fromkeys(stores, 0), {n: outs[n][1][-2000:] for n in stores}
        assert all(_results(root, name) == reference for name in stores)
        logs = {name: _log(root, name) for name in stores}
        # one build of each shared entry: the encoder's copy, the interaction's steps, the scorer's training
        built = {
            "encoder": sum(log.count("copied into the cache") + log.count(": trained now") for log in logs.values()),
            "interaction": sum(log.count("interaction [collect] running") for log in logs.values()),
            "pretrained": sum(log.count("pretrained scorer: training on") for log in logs.values()),
        }
        entries = _entries(tmp_path)
        report = {"exit codes": codes, "built": built, "wall_s": round(wall), "alone_s": round(alone_s), "entries": len(entries)}
        waits = [line for out, _ in outs.values() for line in out.splitlines() if line.startswith("cache: waiting for")]
        report["waiting lines"] = waits[:4]
        assert built == {"encoder": 1, "interaction": 1, "pretrained": 1}, report
        assert len(entries) == 3 and not any((tmp_path / "interaction" / ".building").glob("*")), report
        assert waits and all("being built by pid" in w for w in waits), report
        report["versions"] = _registrations(server_uri, root, ["A", "B"])
        assert sorted(report["versions"].values()) == [1, 2]
        print(json.dumps(report, indent=2))
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def test_two_registrations_at_once_in_one_new_sqlite_store_get_versions_1_and_2(tmp_path):
    """Two jobs that make one sqlite store at once (MLflow's first-use migration), each log a model
    and register it: versions 1 and 2, each tagged with its own run."""
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'shared.db'}"
    worker = [sys.executable, str(REPO / "tests" / "register_worker.py"), uri]
    jobs = [subprocess.Popen([*worker, str(tmp_path / f"r{i}")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(2)]  # fmt: skip
    outs = [job.communicate(timeout=300) for job in jobs]
    assert [job.returncode for job in jobs] == [0, 0], [err[-2000:] for _, err in outs]
    made = dict(out.split() for out, _ in outs)  # run id -> version
    assert sorted(made.values()) == ["1", "2"]
    client = MlflowClient(uri, registry_uri=uri)
    versions = {v.tags["pipeline_run_id"]: str(v.version) for v in client.search_model_versions("name='mart-scorer'")}
    assert versions == made


def _wait_for(predicate, what: str, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.5)


def test_a_builder_killed_mid_build_on_a_2_node_cluster_leaves_its_waiter_to_resume_and_finish(alone, tmp_path):
    """Two pipelines as jobs of one 2-node Ray cluster, started 1 s apart on cold caches: whichever
    builds the interaction is SIGKILLed once its first step is done and the other waits for it;
    the other takes the build over (the finished step skipped) and ends with the run alone's results."""
    reference, _, _ = alone
    cluster = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "two_node_cluster.py")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        address = cluster.stdout.readline().strip()
        assert address, "the cluster did not start"
        root, ray = tmp_path / "kill", {"address": address, "num_actors": 2, "actor_num_cpus": 0.5}
        jobs = {}
        for name in ("P1", "P2"):
            jobs[name] = _start(_config(root, name, ray=ray), start_new_session=True)
            time.sleep(1)
        owners = root / "interaction" / ".locks"
        building = root / "interaction" / ".building"

        def builder_half_way() -> bool:
            waiting = any("cache: waiting for" in _log_so_far(root, n) for n in jobs)
            return waiting and any(owners.glob("*.owner.json")) and any(building.glob("*/stages/memory.json"))

        _wait_for(builder_half_way, "one pipeline half-way through the interaction while the other waits")
        (owner,) = owners.glob("*.owner.json")
        pid = json.loads(owner.read_text())["pid"]
        killed = next(n for n, job in jobs.items() if job.pid == pid)
        survivor = next(n for n in jobs if n != killed)
        os.killpg(pid, signal.SIGKILL)
        jobs[killed].communicate()
        out, err = jobs[survivor].communicate(timeout=900)
        assert jobs[survivor].returncode == 0, err[-3000:]
        assert _results(root, survivor) == reference
        log = _log(root, survivor)
        assert "interaction [memory] complete for this config, skipped" in log  # the dead build, taken over
        assert "interaction [collect] running" in log and "cache: waiting for" in out
        assert not any(building.glob("*")) and len(_entries(root)) == 3
        report = {"killed": killed, "exit": jobs[killed].returncode, "survivor": survivor}
        print(json.dumps({**report, "waited": [line for line in out.splitlines() if line.startswith("cache:")][:3]}, indent=2))
    finally:
        cluster.stdin.close()
        cluster.wait(timeout=60)


def _log_so_far(root: Path, name: str) -> str:
    path = root / name / "logs" / "pipeline.log"
    return path.read_text("utf-8", "ignore") if path.exists() else ""


def test_a_truncated_shard_in_the_cached_collection_is_a_named_corrupt_entry_not_a_result(alone, tmp_path):
    """A cached interaction whose episode shard lost its tail: a pipeline that needs it (another
    pretraining on it) stops with exit 1, naming the entry, the file and the rebuild command."""
    source = next(p for p in _entries(alone[2]) if (p / "collect").exists())
    cache_root = tmp_path / "interaction"
    shutil.copytree(source.parent, cache_root, ignore=shutil.ignore_patterns("pretrained"))
    shard = sorted((cache_root / source.name / "collect" / "episodes").glob("part-*.parquet"))[0]
    size = shard.stat().st_size
    with open(shard, "r+b") as f:
        f.truncate(size // 2)
    job = _start(_config(tmp_path, "P", **{"pretrain.optim": {"epochs": 2, "tasks_per_batch": 2, "val_fraction": 0.34}}))
    out, err = job.communicate(timeout=900)
    assert job.returncode == 1, err[-3000:]
    relative = shard.relative_to(cache_root / source.name)
    assert f"corrupt cache entry (interaction on generated homes): {relative} holds {size // 2} bytes" in err
    assert f"mart cache remove {cache_root / source.name}" in err and "Traceback" not in err
    assert not (tmp_path / "P" / "stages" / "pretrain.json").exists()
