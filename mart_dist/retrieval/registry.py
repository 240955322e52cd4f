"""A trained scorer as an MLflow model (``pyfunc``) and its versions in the model registry.

:func:`log_scorer` logs a finished training's scorer from the run that trained it as a
self-contained bundle: the scorer folder (adapter or backbone, score head, processor, the copy
of stage 1's encoder and the eye projector when it has them) plus, when they are local folders,
its base model and the pretrained scorer it was fine-tuned from, with ``scorer.json``'s paths
relative to the bundle. :func:`register` makes it a version of a registered model, and
:func:`fetch_scorer` brings a ``models:/<name>/<version>`` back as a scorer folder that
``mart evaluate`` reads like any other.

The model scores (query, candidate) rows; rows of one query (same task, o_1 feedback and image)
are scored together, as the MART retriever scores one query's candidates:

========== ============================================================================
task        the tasks-table row of the query's task (JSON)
feedback    the feedback of the query's first observation o_1
start_image o_1's PNG, base64 (empty: no image)
reference   the candidate: its memory-table row (JSON, step images as base64 PNG)
score       out: the scorer's score (with the stage-1 prior when it was trained with one)
========== ============================================================================
"""

from __future__ import annotations

import base64
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import mlflow.pyfunc

from ..errors import InputError
from ..records import Task, Trajectory, from_row, to_row
from ..tracking import tracking_store
from .scorer import LOCAL_PATHS, RELATIVE, SCORER_FILE, _field, read_meta

BUNDLE = "bundle"  # the model's one artifact: bundle/scorer/ (+ bundle/base_model/, bundle/init_from/)
MODEL_NAME = "scorer"  # the logged model's name in its run
DESCRIPTION = "MART's Bradley-Terry scorer (mart-dist), one version per pipeline run"
COLUMNS = ("task", "feedback", "start_image", "reference")


class ScorerModel(mlflow.pyfunc.PythonModel):
    """The pyfunc flavour of a trained scorer: (query, candidate) rows in, scores out."""

    def load_context(self, context) -> None:
        from .retrievers import MartRetriever

        self.retriever = MartRetriever(Path(context.artifacts[BUNDLE]) / "scorer")

    def predict(self, context, model_input, params=None):
        import pandas as pd

        from .retrievers import Query

        missing = [c for c in COLUMNS if c not in model_input.columns]
        if missing:
            raise InputError(f"scorer model input: missing columns {missing} (expects {list(COLUMNS)})")
        scores = [0.0] * len(model_input)
        groups: dict[tuple, list[int]] = {}
        for i, row in enumerate(model_input.itertuples(index=False)):
            groups.setdefault((row.task, row.feedback, row.start_image), []).append(i)
        for (task, feedback, image), rows in groups.items():
            query = Query(from_row(Task, json.loads(task)), feedback, _image(image))
            trajs = [trajectory_from_json(model_input["reference"].iloc[i]) for i in rows]
            by_id = dict(self.retriever.rank(query, trajs))
            for i, t in zip(rows, trajs):
                scores[i] = float(by_id[t.traj_id])
        return pd.DataFrame({"score": scores})


def _image(text: str):
    from ..images import decode_png

    return decode_png(base64.b64decode(text)) if text else None


def trajectory_to_json(traj: Trajectory) -> str:
    row = to_row(traj)
    for s in row["steps"]:
        s["image"] = base64.b64encode(s["image"]).decode() if s["image"] is not None else None
    return json.dumps(row)


def trajectory_from_json(text: str) -> Trajectory:
    row = json.loads(text)
    for s in row["steps"]:
        s["image"] = base64.b64decode(s["image"]) if s["image"] is not None else None
    return from_row(Trajectory, row)


def query_rows(task: Task, feedback: str, start_image: bytes | None, references: list[Trajectory]):
    """The model's input for one query and its candidates (a pandas DataFrame)."""
    import pandas as pd

    image = base64.b64encode(start_image).decode() if start_image is not None else ""
    task_json = json.dumps(asdict(task))
    rows = [(task_json, feedback, image, trajectory_to_json(t)) for t in references]
    return pd.DataFrame(rows, columns=list(COLUMNS))


def bundle(scorer_dir: Path, out: Path) -> Path:
    """``out/scorer`` (a copy of ``scorer_dir``) with its local folders beside it, ``scorer.json``'s
    paths relative to it: a folder that scores anywhere."""
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(scorer_dir, out / "scorer")
    meta = read_meta(scorer_dir)
    relative = []
    for key in LOCAL_PATHS:
        holder, name = _field(meta, key)
        value = holder.get(name)
        if name == "warm_start":  # where training started; scoring does not need it
            holder[name] = None
        elif value and Path(value).exists():
            target = out / name  # base_model, init_from
            shutil.copytree(value, target, ignore=shutil.ignore_patterns("adapter", "optimizer*"))
            holder[name] = f"../{name}"
            relative.append(key)
    (out / "scorer" / SCORER_FILE).write_text(json.dumps({**meta, RELATIVE: relative}, indent=2))
    return out


def log_scorer(run_id: str, tracking_uri: str, scorer_dir: Path, example: tuple | None) -> str:
    """Log ``scorer_dir`` as a pyfunc model of run ``run_id``; returns its model URI. ``example``:
    (task, feedback, start_image, references) for the signature and input example."""
    import tempfile

    import mlflow
    import torch
    import transformers
    from mlflow.models import infer_signature

    from .. import __version__

    with tracking_store(tracking_uri), tempfile.TemporaryDirectory() as tmp, mlflow.start_run(run_id=run_id):
        folder = bundle(scorer_dir, Path(tmp) / BUNDLE)
        inputs = query_rows(*example) if example else None
        signature = None
        if inputs is not None:
            model = ScorerModel()
            model.load_context(mlflow.pyfunc.PythonModelContext(artifacts={BUNDLE: str(folder)}, model_config={}))
            signature = infer_signature(inputs, model.predict(None, inputs))
        info = mlflow.pyfunc.log_model(
            name=MODEL_NAME,
            python_model=ScorerModel(),
            artifacts={BUNDLE: str(folder)},
            signature=signature,
            input_example=inputs,
            pip_requirements=[
                f"mart-dist=={__version__}",
                f"torch=={torch.__version__}",
                f"transformers=={transformers.__version__}",
            ],
        )
    return info.model_uri


def register(tracking_uri: str, model_uri: str, name: str, tags: dict[str, str]) -> int:
    """A new version of registered model ``name`` (made if absent) from ``model_uri``."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri, registry_uri=tracking_uri)
    try:
        client.get_registered_model(name)
    except MlflowException:  # missing: made now, unless another pipeline made it since (both race here)
        try:
            client.create_registered_model(name, description=DESCRIPTION)
        except MlflowException as e:
            if e.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
    # a logged model's id as well as its URI: a tracking server asks for both (a local store finds it)
    model_id = model_uri.removeprefix("models:/") if model_uri.startswith("models:/m-") else None
    with tracking_store(tracking_uri):  # the registry finds the logged model through the fluent store
        version = client.create_model_version(name, model_uri, tags=tags, model_id=model_id)
    return int(version.version)


def model_version(uri: str) -> tuple[str, str]:
    """``models:/<name>/<version>`` -> (name, version)."""
    name, _, version = uri.removeprefix("models:/").rpartition("/")
    return name, version


def fetch_scorer(uri: str, tracking_uri: str, dst: Path) -> Path:
    """``models:/<name>/<version>`` downloaded into ``dst`` (once); returns its scorer folder."""
    from mlflow import MlflowClient
    from mlflow.artifacts import download_artifacts

    done = dst / BUNDLE / "scorer" / SCORER_FILE
    if not done.exists():
        tmp = dst.with_name(dst.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            name, version = model_version(uri)
            source = MlflowClient(tracking_uri, registry_uri=tracking_uri).get_model_version_download_uri(name, version)
            path = Path(download_artifacts(artifact_uri=source, dst_path=str(tmp), tracking_uri=tracking_uri))
        except Exception as e:  # noqa: BLE001 - mlflow's errors for an unknown name or version
            raise InputError(f"scorer_dir {uri}: not in the model registry at {tracking_uri} ({type(e).__name__}: {e})") from None
        shutil.rmtree(dst, ignore_errors=True)
        shutil.move(str(path / "artifacts"), str(dst))
        shutil.rmtree(tmp, ignore_errors=True)
    return dst / BUNDLE / "scorer"
