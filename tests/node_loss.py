"""Node-loss drill: a job on a real multi-node Ray cluster on one machine, one node removed mid-job.

    python tests/node_loss.py JOB CONFIG.yaml TRIGGER RESULT.json [--node-returns]

It starts Ray's own multi-node harness (``ray.cluster_utils.Cluster``): a head node with 1 CPU,
where this driver runs, and a worker node with 1 CPU, each with its own raylet. It runs ``mart
JOB --config CONFIG.yaml`` (the CLI, in this process, on that cluster), and when ``TRIGGER`` is
met (a glob under the config's ``output_dir`` (or ``memory_dir``) matches, or ``busy:NAME``: a
process titled ``ray::NAME`` runs on the worker node, NAME a glob such as ``Class.method`` for a
call of that actor method or ``MapBatches(*`` for a Ray Data task; ``A&B``: both at once; optionally ``+SECONDS`` after that) it
removes the worker node: every actor and Ray Train worker on it dies with its raylet. With
``--node-returns`` a fresh worker node joins 2 s later, as an autoscaler replaces a preempted
instance; without it the job must finish on what is left. RESULT.json gets the exit status, when
the node went and which of the job's processes went with it, and how long the job took.

The tests run it as a subprocess: its cluster must not meet the test session's local Ray.
"""

from __future__ import annotations

import fnmatch
import json
import os
import sys
import threading
import time
from pathlib import Path

import yaml


def _lose(cluster, node) -> list[str]:
    """The node's machine is gone: its raylet and every worker process it started (actors, Ray
    Train workers). ``remove_node`` alone kills the raylet, and its actors would keep answering
    the driver over their direct connections until the GCS declared the node dead. Returns the
    lost processes' names (``ray::Class.method`` while a call runs, ``ray::Class`` when idle)."""
    import psutil

    workers = _node_processes(node)
    cluster.remove_node(node, allow_graceful=False)
    names = []
    for w in workers:
        try:
            names.append(w.name())
            w.kill()
        except psutil.NoSuchProcess:
            pass
    return names


def _node_processes(node) -> list:
    import psutil
    from ray._private import ray_constants

    return psutil.Process(node.all_processes[ray_constants.PROCESS_TYPE_RAYLET][0].process.pid).children(recursive=True)


def _met(condition: str, root: Path, node) -> bool:
    if "&" in condition:  # every part at once
        return all(_met(part, root, node) for part in condition.split("&"))
    if condition.startswith("busy:"):  # a process of that title runs on the node
        import psutil

        try:
            return any(fnmatch.fnmatchcase(p.name(), f"ray::{condition[5:]}") for p in _node_processes(node))
        except psutil.NoSuchProcess:
            return False
    return any(root.glob(condition))


def _watch(cluster, node, root: Path, trigger: str, returns: bool, events: dict, job: threading.Thread) -> None:
    condition, _, delay = trigger.partition("+")
    while not _met(condition, root, node):
        if not job.is_alive():
            return  # the job ended before the trigger: RESULT.json has no removed_at_s
        time.sleep(0.05)
    time.sleep(float(delay or 0))
    events["removed_at_s"] = time.monotonic() - events["t0"]
    events["lost"] = _lose(cluster, node)
    if returns:
        time.sleep(2.0)
        cluster.add_node(num_cpus=1)
        events["returned_at_s"] = time.monotonic() - events["t0"]


def run_drill(job: str, cfg: dict, trigger: str, tmp_path: Path, node_returns: bool, timeout: float = 480) -> dict:
    """Run the drill in a subprocess on ``cfg`` (a job config as a dict); returns RESULT.json's content."""
    import subprocess

    config, result = tmp_path / f"{job}.yaml", tmp_path / f"{job}-drill.json"
    config.write_text(yaml.safe_dump(cfg))
    argv = [sys.executable, __file__, job, str(config), trigger, str(result)] + (["--node-returns"] if node_returns else [])
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
    (tmp_path / f"{job}-drill.log").write_text(proc.stdout + proc.stderr)  # the job's terminal, for a post-mortem
    assert proc.returncode == 0 and result.exists(), proc.stdout[-3000:] + proc.stderr[-5000:]
    return json.loads(result.read_text())


def main(job: str, config: str, trigger: str, result: str, returns: bool) -> int:
    import ray
    from ray.cluster_utils import Cluster

    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    # the GCS declares a silent node dead after 3 missed 1-s health checks (Ray's default is about
    # 15 s): a replacement actor is asked for that much sooner, as on a cluster tuned for spot nodes
    health = {"health_check_period_ms": 1000, "health_check_failure_threshold": 3}
    cluster = Cluster(initialize_head=True, connect=True, head_node_args={"num_cpus": 1, "_system_config": health})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    job_cfg = yaml.safe_load(Path(config).read_text())
    root = Path(job_cfg.get("output_dir") or job_cfg["memory_dir"])
    events = {"t0": time.monotonic()}
    from mart_dist.cli import main as mart

    # the job in a thread, the cluster's changes here: Ray starts a node only from the main thread
    outcome: dict = {}
    runner = threading.Thread(target=lambda: outcome.update(rc=mart([job, "--config", config])), daemon=True)
    runner.start()
    try:
        _watch(cluster, worker, root, trigger, returns, events, runner)
        runner.join()
    finally:
        events["seconds"] = time.monotonic() - events.pop("t0")
        ray.shutdown()
        cluster.shutdown()
    rc = outcome.get("rc", 1)  # no rc: the job raised (its traceback is on stderr)
    Path(result).write_text(json.dumps({"rc": rc, **events}))
    return rc


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--node-returns"]
    sys.exit(main(*args, returns="--node-returns" in sys.argv))
