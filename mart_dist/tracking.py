"""MLflow with a real backend store: sqlite by default, artifacts in an explicit folder.

Every run is made by :func:`create_run` (the driver's jobs use it through :func:`mlflow_run`,
Ray Train workers log into the run it made). Inside :func:`run_context` runs become children
of a parent run (the pipeline's: its stages nest under it) and carry its tags (the CLI's
overrides). Experiments are tagged as model-training ones, so the UI opens on their runs.
Params are the whole job config, flattened (``plan.references_per_task``); a key whose *name*
is a secret's (``api_key``, ``token``, ``password``, ...) is dropped, and secrets never enter
configs anyway (they come from env vars).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import MlflowConfig

EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")  # MLflow 3's classic training view
WORKFLOW_TYPE = "workflowType=machine_learning"  # the UI's "Model training" switch, as a URL parameter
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
    """The config's URI, else MLFLOW_TRACKING_URI (clusters), else a sqlite store in ``run_root``;
    a local store's relative path made absolute here, on the driver (Ray Train's workers run in
    another directory, like the data paths they are given)."""
    uri = cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path(run_root) / 'mlflow.db'}"
    return ready_store(absolute_store(uri))


_READY: set[str] = set()  # the sqlite stores this process has made sure of


def ready_store(uri: str) -> str:
    """``uri``, its sqlite store made first (tables created) under a file lock beside it: MLflow's
    first-use migration fails when another process makes the same store at that moment (seen
    with two pipelines started together on one store: "table trace_info already exists")."""
    if not uri.startswith("sqlite:///") or uri in _READY:
        return uri
    from filelock import FileLock
    from mlflow import MlflowClient

    db = Path(uri[len("sqlite:///") :])
    db.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(f"{db}.lock"):
        MlflowClient(tracking_uri=uri)  # makes or upgrades the tables, one process at a time
    _READY.add(uri)
    return uri


def absolute_store(uri: str) -> str:
    """``sqlite:///runs/x.db`` -> ``sqlite:////<cwd>/runs/x.db``, ``mlruns`` -> ``file:///<cwd>/mlruns``;
    absolute and remote stores unchanged."""
    if uri.startswith("sqlite:///"):
        return "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    if "://" not in uri and not uri.startswith(("databricks", "sqlite:")):
        return Path(uri).resolve().as_uri()
    return uri


@dataclass(frozen=True)
class RunRef:
    """Where a run lives: enough for any process (a Ray Train worker) to log into it."""

    uri: str
    run_id: str


@dataclass
class _Context:
    parent: RunRef | None = None
    tags: dict[str, str] = field(default_factory=dict)


_CONTEXT = _Context()


@contextmanager
def run_context(parent: RunRef | None = None, tags: dict[str, str] | None = None) -> Iterator[None]:
    """Runs created inside nest under ``parent`` (same store) and carry ``tags``."""
    global _CONTEXT
    saved = _CONTEXT
    _CONTEXT = _Context(parent or saved.parent, {**saved.tags, **(tags or {})})
    try:
        yield
    finally:
        _CONTEXT = saved


def _experiment(client, name: str, run_root: Path, uri: str = "") -> str:
    """The experiment's id, made if absent (a tracking server keeps the artifacts it serves; a local
    store's go beside the run). Concurrent pipelines on one store may both try to make it."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(name)
    if exp is None:
        served = uri.startswith(("http://", "https://"))
        artifacts = None if served else (Path(run_root) / "mlartifacts").resolve().as_uri()
        try:
            return client.create_experiment(name, artifact_location=artifacts, tags=dict([EXPERIMENT_KIND]))
        except MlflowException:  # a tracking server reports the race as an internal error: is it there now?
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
    _tag_for_training(client, exp)
    return exp.experiment_id


def _tag_for_training(client, exp) -> None:
    if EXPERIMENT_KIND[0] not in exp.tags:
        client.set_experiment_tag(exp.experiment_id, *EXPERIMENT_KIND)


def mark_experiments_for_training(uri: str) -> str | None:
    """Tag every experiment of the store as a model-training one; the id of the newest run's experiment."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    experiments = client.search_experiments()
    for exp in experiments:
        _tag_for_training(client, exp)
    ids = [e.experiment_id for e in experiments]
    runs = client.search_runs(ids, max_results=1, order_by=["attributes.start_time DESC"]) if ids else []
    return runs[0].info.experiment_id if runs else None


def runs_url(host: str, port: int, experiment_id: str | None) -> str:
    """The UI's runs page in its "Model training" mode. MLflow 3 takes the mode (sidebar and pages)
    from the URL's ``workflowType``, else from the browser's last choice, else GenAI; the links
    inside the UI carry it on."""
    page = f"experiments/{experiment_id}/runs" if experiment_id else "experiments"
    return f"http://{host}:{port}/#/{page}?{WORKFLOW_TYPE}"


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
    client = MlflowClient(tracking_uri=uri)
    if resume_file is not None and resume_file.exists():
        run_id = resume_file.read_text().strip()
        if _exists(client, run_id):
            return RunRef(uri, run_id)
        # another job's run (a cache entry's build resumed by a job with its own store): a run of ours
    Path(run_root).mkdir(parents=True, exist_ok=True)
    exp_id = _experiment(client, cfg.experiment, run_root, uri)
    tags = dict(_CONTEXT.tags)
    if _CONTEXT.parent is not None and _CONTEXT.parent.uri == uri:
        tags["mlflow.parentRunId"] = _CONTEXT.parent.run_id
    run_id = client.create_run(exp_id, run_name=cfg.run_name or default_name, tags=tags).info.run_id
    items = [Param(k, v) for k, v in flatten(params).items()]
    for i in range(0, len(items), 100):  # log_batch takes at most 100 params
        client.log_batch(run_id, params=items[i : i + 100])
    if resume_file is not None:
        resume_file.parent.mkdir(parents=True, exist_ok=True)
        resume_file.write_text(run_id)
    return RunRef(uri, run_id)


def _exists(client, run_id: str) -> bool:
    from mlflow.exceptions import MlflowException

    try:
        client.get_run(run_id)
    except MlflowException:
        return False
    return True


@contextmanager
def mlflow_run(cfg: MlflowConfig, run_root: Path, params: dict[str, Any], default_name: str) -> Iterator[Any]:
    """The run :func:`create_run` makes, active for mlflow's fluent API (None when disabled)."""
    ref = create_run(cfg, run_root, params, default_name)
    if ref is None:
        yield None
        return
    import mlflow

    with tracking_store(ref.uri), mlflow.start_run(run_id=ref.run_id) as run:
        yield run


@contextmanager
def tracking_store(uri: str) -> Iterator[None]:
    """mlflow's fluent API (and the registry, which resolves a logged model's ``models:/m-...``
    through it) on ``uri`` inside the block; the process's own setting after it."""
    import mlflow

    exported = os.environ.get("MLFLOW_TRACKING_URI")  # set_tracking_uri exports it: undo that after the block
    before = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(before)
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


def log_once(client, run_id: str, metrics: dict[str, Any], step: int) -> bool:
    """Log ``metrics`` at ``step`` unless the run has them there already: a job resumed after a
    crash redoes the step it had logged but not yet checkpointed. False when skipped."""
    batch = metric_batch(metrics, step)
    if not batch or any(m.step == step for m in client.get_metric_history(run_id, batch[0].key)):
        return False
    client.log_batch(run_id, metrics=batch)
    return True
