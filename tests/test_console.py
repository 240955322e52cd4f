"""Quiet by default: what workers and libraries print goes to the run's log file, progress bars
and stage lines to the terminal."""

from __future__ import annotations

import logging
import sys

from mart_dist.console import progress, quiet, say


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
