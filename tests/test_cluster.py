"""cluster.yaml against Ray's own schema, and a job submitted to a real local Ray cluster."""

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import jsonschema
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


def test_cluster_yaml_validates_against_rays_schema():
    import ray.autoscaler

    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    config = yaml.safe_load((REPO / "cluster.yaml").read_text())
    jsonschema.validate(config, schema)
    types = config["available_node_types"]
    assert {"head", "cpu_rollout", "gpu_rollout", "gpu_train"} <= set(types)
    assert any("ai2thor" in c and "CloudRendering" in c for c in config["setup_commands"])  # build pre-fetch
    broken = dict(config, available_node_types={**types, "head": {**types["head"], "node_config": "m5"}})
    try:
        jsonschema.validate(broken, schema)
    except jsonschema.ValidationError:
        pass
    else:
        raise AssertionError("the schema check accepts anything")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ray_job_submit_runs_a_job_on_a_local_cluster(tmp_path):
    """`ray start --head --block` owns its cluster: terminating it stops that cluster only."""
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ["PATH"], "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    gcs, dash = _free_port(), _free_port()
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    head = subprocess.Popen(
        [
            f"{bin_dir}/ray",
            "start",
            "--head",
            "--block",
            "--num-cpus=2",
            f"--port={gcs}",
            f"--dashboard-port={dash}",
            "--include-dashboard=true",
            "--dashboard-host=127.0.0.1",
            f"--ray-client-server-port={_free_port()}",
            f"--dashboard-agent-listen-port={_free_port()}",
            f"--dashboard-agent-grpc-port={_free_port()}",
            f"--metrics-export-port={_free_port()}",
            f"--runtime-env-agent-port={_free_port()}",
            f"--temp-dir={temp_dir}",
        ],  # its own session dir: other Ray instances never see it
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    address = f"http://127.0.0.1:{dash}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                urllib.request.urlopen(f"{address}/api/version", timeout=2)
                break
            except urllib.error.HTTPError:  # it answers (Ray 2.61 asks for its auth token): it is up
                break
            except OSError:
                assert time.monotonic() < deadline and head.poll() is None, "the head node did not come up"
                time.sleep(1)
        cfg = tmp_path / "memory.yaml"
        out = tmp_path / "memory"
        cfg.write_text(
            yaml.safe_dump(
                {
                    "output_dir": str(out),
                    "benchmark": {"train_scenes": 2, "test_scenes": 1, "tasks_per_scene": 2},
                    "ray": {"num_cpus": 2, "num_actors": 2, "actor_num_cpus": 0.5},
                    "store_images": False,
                }
            )
        )
        for _ in range(20):  # the dashboard answers before its job agent is up
            job = subprocess.run(
                [
                    f"{bin_dir}/ray",
                    "job",
                    "submit",
                    "--address",
                    address,
                    "--working-dir",
                    ".",
                    "--",
                    "mart",
                    "build-memory",
                    "--config",
                    str(cfg),
                ],
                cwd=REPO,
                env=env,
                capture_output=True,
                text=True,
                timeout=300,
            )
            if "No available agent" not in job.stdout + job.stderr:
                break
            time.sleep(3)
        assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
        assert "succeeded" in job.stdout
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["env"] == "babyai" and [s["tasks"] for s in manifest["summary"]] == [4, 2]
    finally:
        head.terminate()
        head.wait(timeout=60)
        shutil.rmtree(temp_dir, ignore_errors=True)
