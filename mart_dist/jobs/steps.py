"""Resumable steps in a folder: the one way to run a stage, in a pipeline's run folder and inside a
cache entry's build (:mod:`mart_dist.cache`).

A step has an identity (its config and its inputs' identities, hashed by :func:`identity`) and the
names it writes under the folder. ``<folder>/stages/<step>.json`` marks it finished with its
identity: a step whose marker matches is skipped; otherwise it runs, resuming what an interrupted
run with the same identity left (episodes, checkpoints). Outputs left by a run with another
identity are stale (old pairs would attach to new trajectories) and are deleted first; this only
ever happens in a folder that one job owns (a run folder, a cache entry's private build folder).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from .. import profiling
from ..strict import identity_dump


def identity(cfg: BaseModel | dict, upstream: list[str]) -> str:
    """A step's config and everything it was fed, as one hash."""
    config = identity_dump(cfg) if isinstance(cfg, BaseModel) else cfg
    blob = json.dumps({"config": config, "upstream": upstream}, sort_keys=True, default=str)
    return hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


def marker(folder: Path, step: str, suffix: str = "") -> Path:
    return Path(folder) / "stages" / f"{step}{suffix}.json"


def done(folder: Path, step: str, ident: str) -> bool:
    path = marker(folder, step)
    return path.exists() and json.loads(path.read_text()).get("identity") == ident


def start(folder: Path, step: str, writes: tuple[str, ...], ident: str, log: Callable[[str], None]) -> None:
    """Record what this step is about to run; delete what a run with another identity left."""
    started, finished = marker(folder, step, ".started"), marker(folder, step)
    previous = json.loads(started.read_text()).get("identity") if started.exists() else None
    if previous != ident and (previous is not None or finished.exists()):
        stale = [Path(folder) / name for name in writes if (Path(folder) / name).exists()]
        for path in stale:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        finished.unlink(missing_ok=True)
        if stale:
            log(f"[{step}] inputs or config changed: removed the stale {', '.join(p.name for p in stale)}")
    started.parent.mkdir(parents=True, exist_ok=True)
    started.write_text(json.dumps({"identity": ident}))


def mark(folder: Path, step: str, cfg: BaseModel | dict, ident: str, seconds: float, phases: dict[str, float]) -> None:
    config = cfg.model_dump(mode="json") if isinstance(cfg, BaseModel) else cfg
    record = {"identity": ident, "config": config, "seconds": seconds, "phases": phases}
    marker(folder, step).write_text(json.dumps(record, indent=2, default=str))


@dataclass
class StepRun:
    """What :func:`run_step` did: the step's identity, and unless it was skipped, its time, its
    phases' times and what its job returned."""

    identity: str
    skipped: bool
    seconds: float = 0.0
    phases: dict[str, float] = field(default_factory=dict)
    value: Any = None


def run_step(
    folder: Path,
    step: str,
    cfg: BaseModel,
    upstream: list[str],
    writes: tuple[str, ...],
    job: Callable[[BaseModel], Any],
    log: Callable[[str], None] = print,
    identity_of: dict | None = None,
) -> StepRun:
    """Run ``job(cfg)`` as step ``step`` of ``folder`` unless it finished with this identity (of
    ``cfg``, or of ``identity_of``: the part of it that shapes the output)."""
    ident = identity(cfg if identity_of is None else identity_of, upstream)
    if done(folder, step, ident):
        log(f"[{step}] complete for this config, skipped ({marker(folder, step)})")
        return StepRun(ident, True)
    start(folder, step, writes, ident, log)
    log(f"[{step}] running")
    profiling.take()  # what the step's phases hold is this step's only
    t0 = time.monotonic()
    value = job(cfg)
    run = StepRun(ident, False, time.monotonic() - t0, profiling.take(), value)
    mark(folder, step, cfg, ident, run.seconds, run.phases)
    log(f"[{step}] done in {run.seconds:.0f} s")
    return run
