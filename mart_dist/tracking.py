"""MLflow with a real backend store: sqlite by default, artifacts in an explicit folder.

Every run is made by :func:`create_run` (the driver's jobs use it through :func:`mlflow_run`,
Ray Train workers log into the run it made). Params are the whole job config, flattened
(``plan.references_per_task``); a key whose *name* is a secret's (``api_key``, ``token``,
``password``, ...) is dropped, and secrets never enter configs anyway (they come from env vars).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import MlflowConfig

SECRET_NAMES = frozenset({"api_key", "apikey", "token", "secret", "password", "passwd", "credentials"})
SECRET_SUFFIXES = ("_api_key", "_token", "_secret", "_password")


def is_secret(key: str) -> bool:
    """Whether the last part of a flattened key names a secret (``mllm.max_tokens`` does not)."""
    name = key.rsplit(".", 1)[-1].lower()
    return name in SECRET_NAMES or name.endswith(SECRET_SUFFIXES)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if is_secret(key):
            continue
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = str(v)[:500]
    return out


def tracking_uri(cfg: MlflowConfig, run_root: Path) -> str:
    """The config's URI, else MLFLOW_TRACKING_URI (clusters), else a sqlite store in ``run_root``."""
    return cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(Path(run_root) / 'mlflow.db').resolve()}"


@dataclass(frozen=True)
class RunRef:
    """Where a run lives: enough for any process (a Ray Train worker) to log into it."""

    uri: str
    run_id: str


def create_run(
    cfg: MlflowConfig, run_root: Path, params: dict[str, Any], default_name: str, resume_file: Path | None = None
) -> RunRef | None:
    """A new run with ``params`` (None when tracking is disabled). With ``resume_file``, a rerun
    reopens the run whose id that file holds, and a new run's id is written there."""
    if not cfg.enabled:
        return None
    from mlflow import MlflowClient
    from mlflow.entities import Param

    uri = tracking_uri(cfg, run_root)
    if resume_file is not None and resume_file.exists():
        return RunRef(uri, resume_file.read_text().strip())
    Path(run_root).mkdir(parents=True, exist_ok=True)
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(cfg.experiment)
    exp_id = (
        exp.experiment_id
        if exp
        else client.create_experiment(cfg.experiment, artifact_location=(Path(run_root) / "mlartifacts").resolve().as_uri())
    )
    run_id = client.create_run(exp_id, run_name=cfg.run_name or default_name).info.run_id
    items = [Param(k, v) for k, v in flatten(params).items()]
    for i in range(0, len(items), 100):  # log_batch takes at most 100 params
        client.log_batch(run_id, params=items[i : i + 100])
    if resume_file is not None:
        resume_file.parent.mkdir(parents=True, exist_ok=True)
        resume_file.write_text(run_id)
    return RunRef(uri, run_id)


@contextmanager
def mlflow_run(cfg: MlflowConfig, run_root: Path, params: dict[str, Any], default_name: str) -> Iterator[Any]:
    """The run :func:`create_run` makes, active for mlflow's fluent API (None when disabled)."""
    ref = create_run(cfg, run_root, params, default_name)
    if ref is None:
        yield None
        return
    import mlflow

    exported = os.environ.get("MLFLOW_TRACKING_URI")  # set_tracking_uri exports it: undo that after the run
    mlflow.set_tracking_uri(ref.uri)
    try:
        with mlflow.start_run(run_id=ref.run_id) as run:
            yield run
    finally:
        if exported is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = exported


def metric_batch(metrics: dict[str, Any], step: int) -> list:
    """MLflow ``Metric`` entities for the finite numbers in ``metrics`` (for ``log_batch``)."""
    import math
    import time

    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    return [Metric(k, float(v), now, step) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)]
