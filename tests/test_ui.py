"""`mart ui`: the MLflow UI on 127.0.0.1, on the runs, and nothing left behind when it is stopped."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

from mart_dist.config import MlflowConfig
from mart_dist.tracking import create_run


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _table() -> list[tuple[int, int, int, str]]:
    out = subprocess.run(["ps", "-eo", "pid=,ppid=,pgid=,args="], capture_output=True, text=True).stdout.splitlines()
    return [(int(p), int(pp), int(g), a) for p, pp, g, a in (line.split(None, 3) for line in out if line.strip())]


@pytest.mark.slow
@pytest.mark.parametrize("sig, workers", [(signal.SIGTERM, ["--workers", "2"]), (signal.SIGINT, [])])
def test_mart_ui_serves_the_runs_and_stops_its_server(tmp_path, sig, workers):
    root = tmp_path / "run"
    create_run(MlflowConfig(tracking_uri=f"sqlite:///{root / 'mlflow.db'}"), root, {"a": 1}, "collect")
    port = _port()
    ui = subprocess.Popen(
        [sys.executable, "-m", "mart_dist", "ui", "--root", str(root), "--port", str(port), *workers],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        first = ui.stdout.readline()
        assert f"http://127.0.0.1:{port}/#/experiments/" in first and "/runs?workflowType=machine_learning" in first
        deadline, up = time.time() + 120, False
        while time.time() < deadline and not up:
            try:
                up = urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2).status == 200
            except OSError:
                time.sleep(0.5)
        assert up, "the MLflow server did not come up"
        (group,) = {g for p, pp, g, _ in _table() if pp == ui.pid}  # the server leads its own process group
        assert len([1 for *_, g, _ in _table() if g == group]) >= 2  # the server and its workers
        os.kill(ui.pid, sig)
        assert ui.wait(timeout=30) == 0
        time.sleep(1)
        assert [a for p, pp, g, a in _table() if g == group] == []
    finally:  # a failed assertion must not leave the server behind either
        for _, ppid, leader, _ in _table():
            if ppid == ui.pid:
                os.killpg(leader, signal.SIGKILL)
        ui.kill()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=2)
