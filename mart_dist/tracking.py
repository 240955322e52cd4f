"""MLflow with a real backend store: sqlite by default, artifacts in an explicit folder.

Params are the whole job config, flattened (``plan.references_per_task``); any key that looks
like a secret is dropped, and secrets never enter configs anyway (they come from env vars).
"""
from __future__ import annotations

import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from .config import MlflowConfig

_SECRET = re.compile(r"(api_?key|token|secret|password)", re.IGNORECASE)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if _SECRET.search(key):
            continue
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = str(v)[:500]
    return out


def tracking_uri(cfg: MlflowConfig, run_root: Path) -> str:
    """The config's URI, else MLFLOW_TRACKING_URI (clusters), else a sqlite store in ``run_root``."""
    return cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(Path(run_root) / 'mlflow.db').resolve()}"


@contextmanager
def mlflow_run(cfg: MlflowConfig, run_root: Path, params: dict[str, Any], default_name: str) -> Iterator[Any]:
    """Yield an active MLflow run (or None when tracking is disabled)."""
    if not cfg.enabled:
        yield None
        return
    import mlflow

    Path(run_root).mkdir(parents=True, exist_ok=True)
    exported = os.environ.get("MLFLOW_TRACKING_URI")  # set_tracking_uri exports it: undo that after the run
    mlflow.set_tracking_uri(tracking_uri(cfg, run_root))
    try:
        yield from _run(mlflow, cfg, run_root, params, default_name)
    finally:
        if exported is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = exported


def _run(mlflow, cfg: MlflowConfig, run_root: Path, params: dict[str, Any], default_name: str) -> Iterator[Any]:
    exp = mlflow.get_experiment_by_name(cfg.experiment)
    if exp is None:
        artifacts = (Path(run_root) / "mlartifacts").resolve().as_uri()
        exp_id = mlflow.create_experiment(cfg.experiment, artifact_location=artifacts)
    else:
        exp_id = exp.experiment_id
    with mlflow.start_run(experiment_id=exp_id, run_name=cfg.run_name or default_name) as run:
        flat = flatten(params)
        items = list(flat.items())
        for i in range(0, len(items), 100):  # log_params takes batches of at most 100
            mlflow.log_params(dict(items[i : i + 100]))
        yield run


def metric_batch(metrics: dict[str, Any], step: int) -> list:
    """MLflow ``Metric`` entities for the finite numbers in ``metrics`` (for ``log_batch``)."""
    import math
    import time

    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    return [Metric(k, float(v), now, step) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)]
