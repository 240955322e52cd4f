""".ci/bootstrap, the README's two set-up commands: its checks, and that a second run reuses .venv.

The script runs from a copy of the repository's files it reads (itself and pyproject.toml) in a
temporary folder. Its .venv there is fake: ``pip``, ``ruff`` and ``python`` are shell scripts that
record how they were called, because a real install takes minutes and needs the package index;
CI's fresh clone runs the real install through ``.ci/run``."""

import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
RECORDER = '#!/bin/sh\necho "$(basename "$0") $*" >> "$(dirname "$0")/../calls"\n'


def _tree(tmp_path: Path) -> Path:
    (tmp_path / ".ci").mkdir()
    shutil.copy(REPO / ".ci" / "bootstrap", tmp_path / ".ci" / "bootstrap")
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    bin_ = tmp_path / ".venv" / "bin"
    bin_.mkdir(parents=True)
    for tool in ("python", "pip", "ruff", "mart"):
        (bin_ / tool).write_text(RECORDER)
        (bin_ / tool).chmod((bin_ / tool).stat().st_mode | stat.S_IEXEC)
    return tmp_path


def _run(tree: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(tree / ".ci" / "bootstrap"), *args], capture_output=True, text=True, env={**os.environ, **env}
    )


def _calls(tree: Path) -> list[str]:
    path = tree / ".venv" / "calls"
    return path.read_text().splitlines() if path.exists() else []


def test_an_unknown_target_exits_2_with_the_usage(tmp_path):
    proc = _run(_tree(tmp_path), "deploy")
    assert proc.returncode == 2
    assert "usage: bash .ci/bootstrap pipeline" in proc.stderr and "bash .ci/bootstrap test" in proc.stderr
    assert _calls(tmp_path) == []


def test_a_python_older_than_3_10_is_named_and_nothing_is_installed(tmp_path):
    tree = _tree(tmp_path)
    old = tmp_path / "python3.9"
    old.write_text('#!/bin/sh\n[ "$1" = --version ] && echo "Python 3.9.18"\nexit 1\n')
    old.chmod(0o755)
    proc = _run(tree, "test", PYTHON=str(old))
    assert proc.returncode == 2
    assert "Python 3.9.18" in proc.stderr and "3.10 or later" in proc.stderr
    assert _calls(tree) == []


@pytest.mark.parametrize("index", ["", "https://example.invalid/whl/cpu"])
def test_torch_is_pinned_and_first_and_a_second_run_reuses_the_install(tmp_path, index):
    tree = _tree(tmp_path)
    first = _run(tree, "test", "-m", "not slow", TORCH_INDEX_URL=index)
    assert first.returncode == 0, first.stderr
    extra = f" --extra-index-url {index}" if index else ""
    assert _calls(tree) == [
        f"pip install -q torch==2.13.0{extra}",
        "pip install -q -e .[dev,gpu,ai2thor]",
        "ruff check .",
        "ruff format --check .",
        "python -m pytest -q -m not slow",
    ]
    (tree / ".venv" / "calls").unlink()
    assert _run(tree, "pipeline", "output_dir=runs/x", TORCH_INDEX_URL=index).returncode == 0
    # the test extras' install holds the pipeline's: nothing is installed again
    assert _calls(tree) == ["mart pipeline --config jobs/pipeline.yaml output_dir=runs/x"]
    (tree / "pyproject.toml").write_text((tree / "pyproject.toml").read_text() + "\n# changed\n")
    (tree / ".venv" / "calls").unlink()
    assert _run(tree, "pipeline", TORCH_INDEX_URL=index).returncode == 0
    assert _calls(tree)[:2] == [f"pip install -q torch==2.13.0{extra}", "pip install -q -e ."]


def test_dev_installs_the_dev_extras_and_lints_without_the_tests(tmp_path):
    """``.ci/run``'s first step: the test target's install and lint, then it runs the README's
    test command itself."""
    tree = _tree(tmp_path)
    assert _run(tree, "dev", TORCH_INDEX_URL="").returncode == 0
    assert _calls(tree) == [
        "pip install -q torch==2.13.0",
        "pip install -q -e .[dev,gpu,ai2thor]",
        "ruff check .",
        "ruff format --check .",
    ]
    assert "exec .venv/bin/python -m pytest -q" in (REPO / ".ci" / "run").read_text()
