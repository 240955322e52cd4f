"""The main job: build memory -> collect preferences -> train the retriever -> evaluate.

One YAML file holds each stage's settings (the stage job's own config without its paths); the
paths all derive from ``output_dir``::

    <output_dir>/manifest.json, memory/, tasks/   build-memory
    <output_dir>/scene_encoder/                    pretrain-scene-encoder (a copy from the cache)
    <output_dir>/index/{train,test}/               index-memory (stage 1's memory index)
    <output_dir>/pretrain_memory/, pretrain_retriever/   pretrain-retriever (with a pretrain section)
    <output_dir>/collect/                          collect-preferences
    <output_dir>/retriever/                        train-retriever (scorer in retriever/scorer)
    <output_dir>/evaluation/                       evaluate (results.md, plots)
    <output_dir>/mlflow.db, mlartifacts/           every stage's MLflow run
    <output_dir>/stages/<stage>.json               the config a finished stage ran with

The pipeline is a graph of :class:`Stage` s, built in one place (:func:`stage_graph`): each
holds its job's config, the stages it reads and what it writes. A stage's identity is its config
plus the identities of the stages it reads, so a change upstream (e.g. the benchmark seed) reruns
every stage below it. Stages run as :func:`mart_dist.jobs.steps.run_step`: skipped when their
marker matches their identity, else run, resuming what an interrupted run with the same identity
left (episodes, checkpoints), after deleting what a run with another identity left. ``fresh``
deletes ``output_dir`` first (only a folder this pipeline made).

What pipelines share lives beside ``output_dir`` in caches (:mod:`mart_dist.cache`): the scene
encoder (``../scene_encoders/``), the interaction on generated homes and the scorer pretrained on
it (``../interaction/``). Each entry is built once, by one job, however many pipelines need it
at once, and read by all; ``cache_uri`` adds a durable copy on shared storage.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field, ValidationError, model_validator

from .. import cache, storage
from ..config import (
    BuildMemoryConfig,
    CollectConfig,
    ConfigError,
    EvaluateConfig,
    IndexMemoryConfig,
    MlflowConfig,
    PretrainConfig,
    RayConfig,
    SceneEncoderConfig,
    TrainRetrieverConfig,
    _describe,
    _Strict,
)
from ..errors import InputError
from ..tracking import create_run, run_context
from . import steps
from .index_memory import INDEX_DIR, index_path

MARKER = "pipeline.json"
ENCODER = "scene_encoder"  # stage 1's encoder, copied from the encoder cache
REGISTERED_TAG, REGISTERED_FROM_TAG = "mart.registered_model", "mart.registered_from"  # on the pipeline's run
PARENT_RUN_FILE = "mlflow_run_id.txt"  # the pipeline's parent MLflow run
# the fixed stages in order: (the stages each reads, what it writes under output_dir); rounds of
# the interactive loop are inserted between train and evaluate by _with_rounds
STAGES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "memory": ((), ("manifest.json", "memory", "tasks", "expert")),
    # its identity is its own config: trained once per config, cached across runs
    "encoder": ((), (ENCODER,)),
    "index": (("memory", "encoder"), (INDEX_DIR,)),
    # labels interaction: its rollouts are cached by config beside output_dir (pretrain.interaction_data)
    "pretrain": (("encoder",), ("pretrain_memory", "pretrain_retriever")),
    "collect": (("memory", "encoder", "index"), ("collect",)),
    "train": (("memory", "collect", "pretrain"), ("retriever",)),
    "evaluate": (("memory", "train", "encoder", "index"), ("evaluation",)),
}


@dataclass(frozen=True)
class Stage:
    """A stage of the pipeline: its job's config, the stages it reads (its identity takes theirs;
    an optional stage that is off counts as empty), what it writes under output_dir (deleted when
    a run with another identity left it) and the job that runs it (a key of ``RUNNERS``)."""

    config: BaseModel
    reads: tuple[str, ...]
    writes: tuple[str, ...]
    job: str


class PipelineConfig(_Strict):
    """Job ``pipeline``: every stage under one output_dir (build-memory, collect-preferences,
    train-retriever, evaluate; optionally pretrain-retriever and rounds of the interactive loop),
    each skipped when it already ran with the same config and inputs. Stage sections take the
    fields of that stage's job config, minus its paths."""

    output_dir: Path = Path("runs/pipeline")  # every stage's folder, the MLflow store and the logs
    # mirror of output_dir on durable storage (s3://bucket/prefix, gs://..., file:///...): synced after
    # every stage, restored from when output_dir is empty; Ray Train checkpoints go there directly
    storage_uri: str | None = None
    # shared durable storage for the caches that pipelines share (scene encoders, interaction, pretrained
    # scorers): a cache entry missing beside output_dir is fetched from there, one built is uploaded there
    cache_uri: str | None = None
    ray: RayConfig = RayConfig()  # for every stage that does not set its own
    mlflow: MlflowConfig = MlflowConfig()
    # the evaluated scorer, logged as an MLflow model by its training run, becomes a version of this
    # registered model (one per pipeline run; `mart evaluate` takes scorer_dir: models:/<name>/<version>); null: none
    registered_model: str | None = "mart-scorer"
    build_memory: dict[str, Any] = Field(default_factory=dict)
    # pretrain-scene-encoder's fields (stage 1 of retrieval); its benchmark takes the rendering of
    # build_memory's (room colours, tiles, layout) and its own stream seeds; cache_dir defaults to
    # <output_dir>/../scene_encoders, shared by the pipelines there. null: no stage 1 (the plan
    # strategy stage1 and the two-stage methods then cannot run)
    scene_encoder: dict[str, Any] | None = Field(default_factory=dict)
    # index-memory's fields minus the paths (stage 1's memory index of both splits, read by the
    # collection's stage-1 plan and the evaluation); null, or no scene_encoder: no index
    index: dict[str, Any] | None = Field(default_factory=dict)
    # pretrain-retriever's fields minus output_dir; null: no pretraining (train starts from the random local model)
    pretrain: dict[str, Any] | None = None
    # rounds of the interactive loop after the first training: the scorer's top-k over the whole
    # train memory are rolled out, and training continues warm on all collections (rounds.py)
    rounds: int = Field(0, ge=0, le=20)
    round_top_k: int = Field(2, ge=1, le=64)  # references per train task a round rolls out
    round_epochs: int | None = Field(None, ge=1)  # default: the train section's epochs
    collect: dict[str, Any] = Field(default_factory=dict)
    train: dict[str, Any] = Field(default_factory=dict)
    evaluate: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _stages_valid(self):
        stage_graph(self)  # every stage's config is checked before any stage runs
        return self


def stage_configs(cfg: PipelineConfig) -> dict[str, BaseModel]:
    """Each stage's job config, in the order they run."""
    return {name: stage.config for name, stage in stage_graph(cfg).items()}


def stage_graph(cfg: PipelineConfig) -> dict[str, Stage]:
    """The stages that run, in order, with their configs, inputs and outputs."""
    out = cfg.output_dir
    shared = {"ray": cfg.ray.model_dump()}
    tracked = {"mlflow": cfg.mlflow.model_dump()}
    pretrained = {}
    if cfg.pretrain is not None:  # fine-tuning starts from the pretrained scorer
        from .pretrain import pretrained_scorer

        pretrained = {"model": {**_mapping(cfg.train, "model", "train"), "init_from": str(pretrained_scorer(out))}}
    stage1, indexed = {}, cfg.scene_encoder is not None and cfg.index is not None
    if cfg.scene_encoder is not None:
        stage1 = {"scene_encoder": out / ENCODER}
    index_of = lambda split: {"memory_index": index_path(out, split)} if indexed else {}  # noqa: E731
    evaluate_paths = {**stage1, **index_of("test"), "abstain_calibration_dir": out / "collect"} if stage1 else {}
    specs: dict[str, tuple[type[BaseModel], str, dict]] = {
        "memory": (BuildMemoryConfig, "build_memory", {"output_dir": out, **shared}),
        "encoder": (SceneEncoderConfig, "scene_encoder", encoder_paths(cfg, shared, tracked)),
        "index": (IndexMemoryConfig, "index", {"memory_dir": out, **stage1, **shared}),
        "pretrain": (PretrainConfig, "pretrain", pretrain_paths(cfg, stage1, shared, tracked)),
        "collect": (
            CollectConfig,
            "collect",
            {"memory_dir": out, "output_dir": out / "collect", **stage1, **index_of("train"), **shared, **tracked},
        ),
        "train": (
            TrainRetrieverConfig,
            "train",
            {
                "memory_dir": out,
                "collect_dir": out / "collect",
                "output_dir": out / "retriever",
                **stage1,
                **shared,
                **tracked,
                **({"checkpoint_storage": f"{cfg.storage_uri.rstrip('/')}/retriever/ray_train"} if cfg.storage_uri else {}),
            },
        ),
        "evaluate": (
            EvaluateConfig,
            "evaluate",
            {
                "memory_dir": out,
                "scorer_dir": out / "retriever" / "scorer",
                "output_dir": out / "evaluation",
                **evaluate_paths,
                **shared,
                **tracked,
            },
        ),
    }
    built: dict[str, Stage] = {}
    for stage, (cls, section, paths) in specs.items():
        given = getattr(cfg, section)
        if given is None or (stage == "index" and not indexed):
            continue  # an optional stage that is off
        if stage == "train":
            given = {**given, **pretrained}
        if stage in ("encoder", "pretrain"):
            given = {**given, "benchmark": paths.pop("benchmark")}
        if stage == "pretrain" and given.get("labels") == "interaction":
            given = {**given, "collect": {**paths.pop("collect"), **_mapping(given, "collect", "pretrain")}}
        paths.pop("collect", None)
        clash = sorted(set(given) & {k for k in paths if k.endswith("_dir") and k != "cache_dir"})
        if clash:
            raise ConfigError(f"{section}: {clash} derive from output_dir and cannot be set here")
        try:
            built[stage] = Stage(cls.model_validate({**paths, **given}), *STAGES[stage], stage)
        except ValidationError as e:
            raise ConfigError(f"section '{section}':\n{_describe(e)}") from None
    return _with_rounds(cfg, built)


def encoder_paths(cfg: PipelineConfig, shared: dict, tracked: dict) -> dict:
    """The encoder stage's defaults: the cache beside output_dir, the benchmark memory as a curve,
    and a stream benchmark rendered like build_memory's (its own chunk size and seeds)."""
    out = cfg.output_dir
    section = cfg.scene_encoder or {}
    rendering = _benchmark(cfg)
    # the benchmark's seed and split sizes say nothing about the stream: another benchmark seed
    # must find the same cached encoder
    stream = {"seed": 0, "train_scenes": 32, "test_scenes": 1, **_mapping(section, "benchmark", "scene_encoder")}
    return {
        "cache_dir": out.parent / "scene_encoders",
        "cache_uri": cfg.cache_uri,
        "export_dir": out / ENCODER,
        "eval_memory_dir": out,
        "benchmark": {**rendering, **stream},
        **shared,
        **tracked,
    }


def pretrain_paths(cfg: PipelineConfig, stage1: dict, shared: dict, tracked: dict) -> dict:
    """The pretrain stage's defaults: generated homes rendered like build_memory's (their own seed
    and size), and with ``labels: interaction`` stage 1, the rollout cache beside output_dir and
    the collection's agent and plan (the collect section's, minus its paths)."""
    section = cfg.pretrain or {}
    rendering = _benchmark(cfg)
    own = _mapping(section, "benchmark", "pretrain")
    homes = {k: v for k, v in PretrainConfig.model_fields["benchmark"].default.model_dump().items() if k in _HOMES}
    benchmark = {**rendering, **homes, **own}
    collect = {k: v for k, v in cfg.collect.items() if not k.endswith("_dir") and k not in ("memory_index", "scene_encoder")}
    paths = {"output_dir": cfg.output_dir, "benchmark": benchmark, "collect": collect, **shared, **tracked}
    if section.get("labels") == "interaction":
        paths.update({"cache_dir": cfg.output_dir.parent / "interaction", "cache_uri": cfg.cache_uri, **stage1})
    return paths


_HOMES = ("seed", "train_scenes", "test_scenes")  # what makes the pretraining's homes its own


def _benchmark(cfg: PipelineConfig) -> dict:
    """The build_memory section's benchmark (its rendering is every generated home's too)."""
    try:
        memory = BuildMemoryConfig.model_validate({"output_dir": cfg.output_dir, **cfg.build_memory})
    except ValidationError as e:
        raise ConfigError(f"section 'build_memory':\n{_describe(e)}") from None
    return memory.benchmark.model_dump(mode="json")


def _mapping(section: dict, key: str, where: str) -> dict:
    """``section[key]`` where a mapping must be (absent: empty)."""
    value = section.get(key) or {}
    if not isinstance(value, dict):
        raise ConfigError(f"section '{where}': field '{key}' must be a mapping, got {type(value).__name__} {value!r}")
    return value


def _with_rounds(cfg: PipelineConfig, built: dict[str, Stage]) -> dict[str, Stage]:
    """Insert ``round1..N`` between train and evaluate, each reading the training before it;
    evaluate then reads the last round and uses its scorer."""
    from .rounds import RoundConfig

    out, train, collect = cfg.output_dir, built["train"].config, built["collect"].config
    scorer, before = Path(train.output_dir) / "scorer", "train"
    rounds: dict[str, Stage] = {}
    for r in range(1, cfg.rounds + 1):
        collect_dir = out / f"collect_round{r}"
        round_collect = collect.model_copy(
            update={
                "output_dir": collect_dir,
                "references_file": collect_dir / "references.json",
                "mlflow": collect.mlflow.model_copy(update={"run_name": f"collect-round{r}"}),
            }
        )
        round_train = train.model_copy(
            update={
                "output_dir": out / f"retriever_round{r}",
                "extra_collect_dirs": [out / f"collect_round{k}" for k in range(1, r + 1)],
                "model": train.model.model_copy(update={"warm_start": scorer}),
                "optim": train.optim.model_copy(update={"epochs": cfg.round_epochs or train.optim.epochs}),
                "mlflow": train.mlflow.model_copy(update={"run_name": f"train-round{r}"}),
                # its own Ray Train run: in the first training's storage it would resume that run
                "checkpoint_storage": f"{cfg.storage_uri.rstrip('/')}/retriever_round{r}/ray_train" if cfg.storage_uri else None,
            }
        )
        rounds[f"round{r}"] = Stage(
            RoundConfig(scorer_dir=scorer, top_k=cfg.round_top_k, collect=round_collect, train=round_train),
            ("memory", "collect", before),
            (f"collect_round{r}", f"retriever_round{r}"),
            "round",
        )
        scorer, before = Path(round_train.output_dir) / "scorer", f"round{r}"
    evaluate = built.pop("evaluate")
    if rounds:
        evaluate = Stage(
            evaluate.config.model_copy(update={"scorer_dir": scorer}),
            tuple(before if s == "train" else s for s in evaluate.reads),
            evaluate.writes,
            evaluate.job,
        )
    return {**built, **rounds, "evaluate": evaluate}


def run_pipeline(
    cfg: PipelineConfig, fresh: bool = False, log: Callable[[str], None] = print, command: str | None = None
) -> dict:
    """Every stage in order, in ``cfg.output_dir``, which this pipeline holds alone while it runs;
    ``command`` (the CLI's) is recorded in pipeline.json beside the config (``mart report`` cites it)."""
    if fresh:
        remove_output(cfg.output_dir)
    with cache.sole_writer(cfg.output_dir, "pipeline"):
        return _run_stages(cfg, log, command)


def _run_stages(cfg: PipelineConfig, log: Callable[[str], None], command: str | None = None) -> dict:
    out = cfg.output_dir
    if cfg.storage_uri and not (out / MARKER).exists() and storage.exists(cfg.storage_uri, MARKER):
        log(f"restoring {out} from {cfg.storage_uri}")
        storage.download(cfg.storage_uri, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text(json.dumps({"config": cfg.model_dump(mode="json"), "command": command}, indent=2))
    stages = stage_graph(cfg)
    # one parent run per pipeline folder: every stage's run nests under it
    parent = create_run(cfg.mlflow, out, cfg.model_dump(mode="json"), f"pipeline-{out.name}", resume_file=out / PARENT_RUN_FILE)
    timings: dict[str, float] = {}
    phases: dict[str, dict[str, float]] = {}
    results = None
    idents: dict[str, str] = {}
    with run_context(parent):
        for stage, node in stages.items():
            run = steps.run_step(
                out, stage, node.config, [idents.get(d, "") for d in node.reads], node.writes, RUNNERS[node.job], log
            )
            idents[stage], timings[stage] = run.identity, run.seconds
            if run.skipped:
                if stage == "evaluate":
                    results = json.loads((Path(node.config.output_dir) / "results.json").read_text())
                continue
            phases[stage] = run.phases
            if cfg.storage_uri:
                storage.upload(out, cfg.storage_uri)
                log(f"[{stage}] synced to {cfg.storage_uri}")
            if stage == "evaluate":
                results = run.value
    if parent is not None:
        _log_parent(parent, stages, timings, phases)
        if cfg.registered_model:
            _register(parent, stages, cfg.registered_model, log)
        if cfg.storage_uri:  # the run's final tags, the registry: a restored run has them too
            storage.upload(out, cfg.storage_uri)
    return {"timings": timings, "results": results, "evaluation_dir": stages["evaluate"].config.output_dir}


def _log_parent(parent, stages: dict[str, Stage], timings: dict[str, float], phases: dict[str, dict[str, float]]) -> None:
    """The pipeline's run: stage times, the results table (rendered by the UI) and the plots."""
    from mlflow import MlflowClient

    from ..tracking import metric_batch
    from .evaluate import metric_key

    client = MlflowClient(parent.uri)
    seconds = {f"stage_seconds.{k}": v for k, v in timings.items()}
    # a phase may name a method ("retrieval/actors: MART+Abstain"): MLflow takes no "+"
    seconds |= {f"phase_seconds.{s}.{metric_key(p)}": v for s, by_phase in phases.items() for p, v in by_phase.items()}
    client.log_batch(parent.run_id, metrics=metric_batch(seconds, 0))
    evaluation = Path(stages["evaluate"].config.output_dir)
    last_train = [s.config for s in stages.values() if s.job in ("train", "round")][-1]
    training = Path(getattr(last_train, "train", last_train).output_dir)
    if (evaluation / "results.parquet").exists():
        import pandas as pd

        from .. import schemas

        table = schemas.read_table("results", evaluation / "results.parquet").to_pandas()
        client.log_table(parent.run_id, pd.DataFrame(table), "results_table.json")
    plots = [evaluation / n for n in ("results.md", "sr_by_method.png", "figure2.png")] + [training / "learning_curve.png"]
    if "encoder" in stages:
        plots.append(Path(stages["encoder"].config.export_dir) / "pretraining_curves.png")
    for path in plots:
        if path.exists():
            client.log_artifact(parent.run_id, str(path))
    client.set_terminated(parent.run_id)


def _register(parent, stages: dict[str, Stage], name: str, log: Callable[[str], None]) -> None:
    """The evaluated scorer (logged as a model by the run that trained it) as a version of
    registered model ``name``, once per pipeline run; the pipeline's run links the version."""
    from mlflow import MlflowClient

    from ..retrieval.registry import register

    client = MlflowClient(parent.uri, registry_uri=parent.uri)
    tags = client.get_run(parent.run_id).data.tags
    summary = Path(stages["evaluate"].config.scorer_dir).parent / "summary.json"
    model_uri = json.loads(summary.read_text()).get("model_uri") if summary.exists() else None
    if model_uri is None or (tags.get(REGISTERED_FROM_TAG) == model_uri and _registered(client, tags[REGISTERED_TAG])):
        return
    version = register(parent.uri, model_uri, name, {"pipeline_run_id": parent.run_id})
    uri = f"models:/{name}/{version}"
    client.set_tag(parent.run_id, REGISTERED_TAG, uri)
    client.set_tag(parent.run_id, REGISTERED_FROM_TAG, model_uri)
    note = f"The evaluated scorer: registered model [{name} version {version}](#/models/{name}/versions/{version}) (`{uri}`)."
    client.set_tag(parent.run_id, "mlflow.note.content", note)
    log(f"scorer registered as {uri} (mart evaluate takes it as scorer_dir)")


def _registered(client, uri: str) -> bool:
    from ..retrieval.registry import model_version

    try:
        name, version = model_version(uri)
        client.get_model_version(name, version)
    except Exception:  # noqa: BLE001 - mlflow's RestException: not there
        return False
    return True


def remove_output(out: Path) -> None:
    """``--fresh``: delete ``out``, only a folder this pipeline made (or an empty one)."""
    if not out.exists():
        return
    if not (out / MARKER).exists() and any(p.name not in (".lock", ".lock.owner.json") for p in out.iterdir()):
        raise InputError(f"{out}: not a pipeline output folder (no {MARKER}); refusing to delete it for --fresh")
    with cache.sole_writer(out, "pipeline"):  # never under a pipeline that runs there
        pass
    shutil.rmtree(out)


def _index(cfg: IndexMemoryConfig):
    from .index_memory import index_memory

    return index_memory(cfg)


def _encoder(cfg: SceneEncoderConfig):
    from .scene_encoder import pretrain_scene_encoder

    return pretrain_scene_encoder(cfg)


def _round(cfg):
    from .rounds import run_round

    return run_round(cfg)


def _pretrain(cfg: PretrainConfig):
    from .pretrain import pretrain_retriever

    return pretrain_retriever(cfg)


def _memory(cfg: BuildMemoryConfig):
    from .build_memory import build_memory

    return build_memory(cfg)


def _collect(cfg: CollectConfig):
    from .collect import collect_preferences

    return collect_preferences(cfg)


def _train(cfg: TrainRetrieverConfig):
    from .train import train_retriever

    return train_retriever(cfg)


def _evaluate(cfg: EvaluateConfig):
    from .evaluate import evaluate

    return evaluate(cfg)


RUNNERS = {
    "memory": _memory,
    "encoder": _encoder,
    "index": _index,
    "pretrain": _pretrain,
    "collect": _collect,
    "train": _train,
    "round": _round,
    "evaluate": _evaluate,
}
