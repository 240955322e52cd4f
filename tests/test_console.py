"""Quiet by default: what workers and libraries print goes to the run's log file, progress bars
and stage lines to the terminal."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

from mart_dist.console import capture_native_output, progress, quiet, say


def test_quiet_sends_logs_to_the_file_and_progress_to_the_terminal(tmp_path, capsys):
    logger = logging.getLogger("mart-test-library")
    handler = logging.StreamHandler(sys.stderr)
    logger.addHandler(handler)
    try:
        with quiet(tmp_path / "logs" / "job.log"):
            print("a worker's chatter")
            logger.warning("a library warning")
            say("[stage] running")
            with progress(total=1, desc="rollouts") as bar:
                bar.update(1)
        logger.warning("after the block")
    finally:
        logger.removeHandler(handler)
    out, err = capsys.readouterr()
    assert "[stage] running" in out and "rollouts" in err and "after the block" in err
    assert "chatter" not in out + err and "a library warning" not in err
    text = (tmp_path / "logs" / "job.log").read_text()
    assert "a worker's chatter" in text and "a library warning" in text and "[stage]" not in text


def test_verbose_leaves_everything_on_the_terminal(tmp_path, capsys):
    with quiet(tmp_path / "logs" / "job.log", verbose=True):
        print("shown")
    assert "shown" in capsys.readouterr().out and not (tmp_path / "logs").exists()


def test_native_output_and_child_processes_go_to_the_file_once_ray_starts(tmp_path, capfd):
    log = tmp_path / "logs" / "job.log"
    with quiet(log):
        capture_native_output()  # what init_ray does before ray.init
        os.write(2, b"core_worker.cc: a native warning\n")
        subprocess.run(["sh", "-c", "echo a child line; echo a child error >&2"], check=True)
        say("[stage] running")
        with progress(total=1, desc="rollouts") as bar:
            bar.update(1)
    os.write(2, b"after the block\n")
    out, err = capfd.readouterr()
    assert "[stage] running" in out and "rollouts" in err and "after the block" in err
    assert "native" not in err and "child" not in out + err
    text = log.read_text()
    assert "a native warning" in text and "a child line" in text and "a child error" in text
    assert "[stage]" not in text and "rollouts" not in text
