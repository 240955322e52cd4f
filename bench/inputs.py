"""What a bench checks before it starts: each input it reads, with the command that builds it.

A missing input ends the bench with ``error: <path>: missing (build it with <command>)`` and exit
status 2, before any work and without a traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path

PIPELINE = "mart pipeline --config jobs/pipeline.yaml output_dir=RUN (about 45 minutes from a fresh clone)"
SMOKE = "mart pipeline --preset smoke output_dir=RUN (about 2 minutes)"
MEMORY = "mart build-memory --config jobs/build_memory.yaml (output_dir runs/local)"
COLLECTION = "mart collect-preferences --config jobs/collect_preferences.yaml (output_dir runs/local/collect)"
SCORER = "mart train-retriever --config jobs/train_retriever.yaml (output_dir runs/local/retriever)"
DISTRACTORS = "mart build-memory --config jobs/build_memory.yaml output_dir=DIR benchmark.train_scenes=5050"


def require(*needs: tuple[Path, str]) -> None:
    """Each ``(path, command)``: the path must exist, else the bench stops naming the command."""
    for path, command in needs:
        if not Path(path).exists():
            print(f"error: {path}: missing (build it with {command})", file=sys.stderr)
            raise SystemExit(2)


def a_pipeline(run: Path, *parts: str) -> None:
    """``run`` is a finished pipeline's output_dir holding ``parts`` (default: its evaluation)."""
    require(*((Path(run) / p, PIPELINE) for p in (parts or ("evaluation/results.json",))))
