"""Job ``pretrain-retriever``: pretraining of the local scorer on generated scenes.

The local scorer is a tiny LLaVA built from scratch: nothing pretrained is there for LoRA or BT
fine-tuning to adapt (the paper adapts LLaVA, pretrained on web data). The benchmark's generator
supplies what a few thousand noisy SR pairs cannot: unlimited homes. With ``labels: interaction``
(the paper's loop, at the scale generated homes allow) this job

1. builds an expert memory of ``benchmark`` (another seed: homes disjoint from the benchmark's
   train, validation and test homes), indexes it with stage 1, and runs collect-preferences on
   it with the benchmark collection's agent and plan: stage 1's candidates for each generated
   task, rolled out, their measured SRs the labels. This part is cached in
   ``<cache_dir>/<hash>/`` (the hash of the benchmark, planner, collection settings and the
   encoder's identity): a second pipeline with the same settings reuses it;
2. trains the whole scorer on that collection (Ray Train, the same loop, loss and input as
   fine-tuning) in ``<output_dir>/pretrain_retriever``.

With ``labels: generated`` step 1 builds ``<output_dir>/pretrain_memory`` only and the generator's
facts label the candidates (``retrieval.data.generated_groups``): a candidate is useful when it
comes from the task's home and saw one of the task's targets.

BT fine-tuning then starts from ``pretrain_retriever/scorer`` (``model.init_from``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .. import cache
from ..config import BuildMemoryConfig, IndexMemoryConfig, PretrainConfig, TrainRetrieverConfig
from . import steps

MEMORY, RETRIEVER, INTERACTION = "pretrain_memory", "pretrain_retriever", "interaction"
SUMMARY = "summary.json"  # in a finished pretraining's folder
# pretrained scorers shipped with the package, named by shipped_name (a fresh clone pays no interaction)
SHIPPED = Path(__file__).resolve().parent.parent / "assets" / "scorers"
DONE_FILE = "interaction.json"  # in a finished interaction folder: its identity and the collection's summary


def pretrained_scorer(output_dir: Path) -> Path:
    return Path(output_dir) / RETRIEVER / "scorer"


def pretrain_retriever(cfg: PretrainConfig) -> dict:
    from ..tracking import tracking_uri
    from .train import train_retriever

    out = Path(cfg.output_dir)
    # every run in this job's store (the pipeline's), wherever the cached data lives
    uri = tracking_uri(cfg.mlflow, out)
    cfg = cfg.model_copy(update={"mlflow": cfg.mlflow.model_copy(update={"tracking_uri": uri})})
    interaction = cfg.labels == "interaction"
    memory = None if interaction else _generated_memory(cfg, out / MEMORY)
    train = TrainRetrieverConfig(
        memory_dir=memory or out,
        collect_dir=memory or out,
        output_dir=out / RETRIEVER,
        model=cfg.model,
        optim=cfg.optim,
        distributed=cfg.distributed,
        ray=cfg.ray,
        mlflow=cfg.mlflow.model_copy(update={"run_name": cfg.mlflow.run_name or "pretrain-retriever"}),
        generated_references=cfg.references_per_task,
        scene_encoder=cfg.scene_encoder,
        data="collection" if interaction else "generated",
    )
    if not interaction:
        return train_retriever(train)
    entry = pretrained_entry(cfg)

    def build(folder: Path) -> None:
        """The shipped copy of this config's scorer, else a training on the cached interaction."""
        shipped = SHIPPED / entry.key
        if (shipped / SUMMARY).exists():
            shutil.rmtree(folder, ignore_errors=True)
            shutil.copytree(shipped, folder)
            print(f"pretrained scorer: shipped with the package ({shipped.name}), nothing collected or trained")
            return
        data = interaction_data(cfg)
        print(f"pretrained scorer: training on the interaction in {data}")
        train_retriever(train.model_copy(update={"memory_dir": data, "collect_dir": data / "collect", "output_dir": folder}))

    if cache.published(entry):  # checked once: ensure's own check is for the entry that is not there yet
        print(f"pretrained scorer: cached in {entry.path}")
        return _hand_over(entry.path, out)
    return _hand_over(cache.ensure(entry, build, remote=cfg.cache_uri), out)


def pretrained_entry(cfg: PretrainConfig) -> cache.Entry:
    """Where the scorer pretrained on this config's interaction lives: trained once per
    (interaction, model, optimiser, workers), in ``<cache_dir>/pretrained/<interaction>-<training>/``
    (the name a shipped copy has too)."""
    from ..retrieval.stage1.encoder import config_hash

    interaction = interaction_entry(cfg)
    training = training_identity(cfg)
    return cache.Entry(
        interaction.root / "pretrained",
        f"{interaction.key}-{config_hash(training)}",
        {"interaction": interaction.key, "training": training},
        "pretrained scorer",
        "rerun `mart pretrain-retriever` (or the pipeline) with this config",
        legacy=lambda path: (path / SUMMARY).exists(),
    )


def pretrained_dir(cfg: PretrainConfig) -> Path:
    return pretrained_entry(cfg).path


def training_identity(cfg: PretrainConfig) -> dict:
    return {k: getattr(cfg, k).model_dump(mode="json") for k in ("model", "optim", "distributed")}


def shipped_name(cached: Path) -> str:
    """A shipped scorer's folder name: its cache entry's (the interaction's hash, then the training's)."""
    return Path(cached).name


def ship(cached: Path) -> Path:
    """Copy a finished pretraining (``pretrained_dir``) into the package's shipped scorers, without
    what names this machine (its MLflow run, the cache's marker)."""
    target = SHIPPED / shipped_name(cached)
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(cached / "scorer", tmp / "scorer", ignore=shutil.ignore_patterns("mlflow_run_id.txt"))
    shutil.copy2(cached / "learning_curve.png", tmp / "learning_curve.png")
    summary = {k: v for k, v in json.loads((cached / SUMMARY).read_text()).items() if k not in ("mlflow_run_id", "model_uri")}
    (tmp / SUMMARY).write_text(json.dumps(summary, indent=2))
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)
    return target


def _hand_over(cached: Path, out: Path) -> dict:
    """The pretrained scorer of the cache, copied into this run's pretrain_retriever/."""
    shutil.rmtree(out / RETRIEVER, ignore_errors=True)
    (out / RETRIEVER).mkdir(parents=True)
    # the scorer records its base model relative to itself (a movable run): the base goes with it
    for name in ("scorer", "base_model", "learning_curve.png", "summary.json"):
        if (cached / name).is_dir():
            shutil.copytree(cached / name, out / RETRIEVER / name)
        elif (cached / name).exists():
            shutil.copy2(cached / name, out / RETRIEVER / name)
    return json.loads((cached / "summary.json").read_text())


def _generated_memory(cfg: PretrainConfig, memory: Path) -> Path:
    from .build_memory import build_memory

    manifest = memory / "manifest.json"
    if not manifest.exists() or json.loads(manifest.read_text())["benchmark"] != cfg.benchmark.model_dump(mode="json"):
        build_memory(BuildMemoryConfig(output_dir=memory, benchmark=cfg.benchmark, planner=cfg.planner, ray=cfg.ray))
    return memory


def interaction_identity(cfg: PretrainConfig) -> dict:
    """What the generated homes' interaction depends on: the homes, the planner, the collection's
    agent and plan, and stage 1 (by its config hash)."""
    from ..retrieval.stage1.encoder import encoder_meta

    collect = cfg.interaction_collect(Path("."), None).model_dump(
        mode="json", exclude={"memory_dir", "output_dir", "memory_index", "scene_encoder", "ray", "mlflow"}
    )
    return {
        "benchmark": cfg.benchmark.model_dump(mode="json"),
        "planner": cfg.planner.identity(),
        "collect": collect,
        "encoder": encoder_meta(cfg.scene_encoder)[1]["config_hash"],
    }


def interaction_entry(cfg: PretrainConfig) -> cache.Entry:
    from ..retrieval.stage1.encoder import config_hash

    ident = interaction_identity(cfg)
    root = Path(cfg.cache_dir or Path(cfg.output_dir) / INTERACTION)

    def legacy(path: Path) -> bool:  # older versions wrote their done file last, without a marker
        done = path / DONE_FILE
        return done.exists() and json.loads(done.read_text())["identity"] == ident

    rebuild = "rerun `mart pretrain-retriever` (or the pipeline) with this config"
    return cache.Entry(root, config_hash(ident), ident, "interaction on generated homes", rebuild, legacy)


def interaction_folder(cfg: PretrainConfig) -> Path:
    return interaction_entry(cfg).path


def interaction_data(cfg: PretrainConfig) -> Path:
    """The generated homes' memory, index and collection (``collect/``) for this config: found in
    the cache, else built there once, however many jobs ask at once (an interrupted build resumes
    its steps and its collection)."""
    entry = interaction_entry(cfg)
    if cache.published(entry):
        print(f"interaction on generated homes: cached in {entry.path}")
        return entry.path
    return cache.ensure(entry, lambda folder: _build_interaction(cfg, entry, folder), remote=cfg.cache_uri)


def _build_interaction(cfg: PretrainConfig, entry: cache.Entry, folder: Path) -> None:
    """build-memory, index-memory and collect-preferences as the steps of one cache entry, in its
    private build folder. Their identities leave out the run's own paths (its copy of stage 1,
    which the entry's identity names by hash): another job resumes what a dead builder left."""
    from .build_memory import build_memory
    from .collect import collect_preferences
    from .index_memory import INDEX_DIR, index_memory, index_path

    folder = Path(folder).resolve()
    own = {"scene_encoder", "ray", "mlflow"}
    memory = BuildMemoryConfig(output_dir=folder, benchmark=cfg.benchmark, planner=cfg.planner, ray=cfg.ray)
    index = IndexMemoryConfig(memory_dir=folder, scene_encoder=cfg.scene_encoder, splits=["train"], ray=cfg.ray)
    collect = cfg.interaction_collect(folder, index_path(folder, "train"))
    collect = collect.model_copy(update={"mlflow": collect.mlflow.model_copy(update={"run_name": "collect-interaction"})})
    done = [entry.key]
    for step, job_cfg, writes, job in (
        ("memory", memory, ("manifest.json", "memory", "tasks", "expert"), build_memory),
        ("index", index, (INDEX_DIR,), index_memory),
        ("collect", collect, ("collect",), collect_preferences),
    ):
        ident = job_cfg.model_dump(mode="json", exclude=own)
        run = steps.run_step(folder, step, job_cfg, done, writes, job, lambda m: print(f"interaction {m}"), ident)
        done.append(run.identity)
    summary = json.loads(steps.marker(folder, "collect").read_text())
    (folder / DONE_FILE).write_text(json.dumps({"identity": entry.identity, "collect_seconds": summary["seconds"]}, indent=2))
