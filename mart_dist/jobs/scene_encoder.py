"""Job ``pretrain-scene-encoder``: stage 1's encoder, trained once per config and cached.

The stream: chunk n is a generated benchmark (``benchmark`` with the seed
``stable_seed(seed, "scene-encoder", n)``) whose homes the expert planner solves in a Ray task
while the driver trains on the chunks already there. A held-out chunk (its own seed) gives the
curves; ``eval_memory_dir`` adds a benchmark memory's train split as a second curve.

The encoder lands in ``<cache_dir>/<config hash>/`` (weights, config, history, curves). A run
with the same config finds it there, or in the encoders shipped with the package
(``mart_dist/assets/scene_encoders/<hash>/``, reproduced by this command: a test checks the
hash), and trains nothing.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import ray

from .. import cache, schemas
from ..config import SceneEncoderConfig
from ..console import progress
from ..errors import InputError
from ..records import Task, Trajectory
from ..retrieval.stage1.encoder import (
    META_FILE,
    EncoderShape,
    SceneEmbedder,
    ViewEncoder,
    config_hash,
    load_stage1,
    save_encoder,
)
from ..seeds import stable_seed
from ..tracking import mlflow_run

SHIPPED = Path(__file__).resolve().parent.parent / "assets" / "scene_encoders"
CURVES_FILE = "pretraining_curves.png"
DISTRACTORS = "distractors"  # the distractor memory's stream: the same for every encoder of a rendering, so curves compare


def chunk_config(cfg: SceneEncoderConfig, index: int | str, stream: str = "scene-encoder"):
    """The generated benchmark of one chunk (``index`` 'heldout': the curves' homes); ``stream``
    'distractors': a chunk of the distractor memory, whose seeds do not depend on ``cfg.seed``."""
    bench = cfg.benchmark
    size = cfg.eval_scenes if index == "heldout" else bench.train_scenes
    seed = stable_seed(DISTRACTORS, index) if stream == DISTRACTORS else stable_seed(cfg.seed, stream, index)
    return bench.model_copy(update={"seed": seed, "train_scenes": size})


@ray.remote(num_cpus=1)
def expert_chunk(
    cfg: SceneEncoderConfig, index: int | str, stream: str = "scene-encoder"
) -> tuple[list[Trajectory], dict[str, list[str]]]:
    """One chunk's expert trajectories (train split of its generated benchmark) and their targets."""
    from ..envs.babyai.benchmark import generate_benchmark
    from ..rollout.plan import expert_plan
    from ..rollout.spec import RolloutSpec
    from ..rollout.worker import EpisodeRunner
    from .build_memory import env_kwargs

    bench = chunk_config(cfg, index, stream)
    tasks: list[Task] = generate_benchmark(bench)["train"]
    # the rollout actor's own class, in this task's process: a chunk is one task's work
    spec = RolloutSpec(memory_dir=Path(cfg.cache_dir), split="train", form="expert", planner=cfg.planner, store_images=True)
    plan = expert_plan(t.task_id for t in tasks)
    _, trajs = EpisodeRunner(spec, "babyai", env_kwargs(bench), [], 0).run_batch(plan, tasks)
    return trajs, {t.task_id: t.targets for t in tasks}


def encoder_entry(cfg: SceneEncoderConfig) -> cache.Entry:
    ident = cfg.identity()
    return cache.Entry(
        Path(cfg.cache_dir),
        config_hash(ident),
        ident,
        "scene encoder",
        "rerun `mart pretrain-scene-encoder` (or the pipeline) with this config",
        legacy=lambda path: (path / META_FILE).exists(),  # older versions published by rename, unmarked
    )


def encoder_dir(cfg: SceneEncoderConfig) -> Path:
    return encoder_entry(cfg).path


def cached_encoder(cfg: SceneEncoderConfig) -> Path | None:
    """The folder of this config's trained encoder when nothing has to be trained for it: in the
    cache, or shipped with the package (then copied into the cache)."""
    entry = encoder_entry(cfg)
    if cache.published(entry):
        return entry.path
    if (SHIPPED / entry.key / META_FILE).exists():
        return cache.ensure(entry, lambda folder: _copy_shipped(entry.key, folder), remote=cfg.cache_uri)
    return None


def _copy_shipped(key: str, folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(SHIPPED / key, folder)


def pretrain_scene_encoder(cfg: SceneEncoderConfig) -> Path:
    """The trained encoder's folder (the cache's; ``export_dir`` when set, a copy). One MLflow run
    either way (in the store beside ``export_dir``, else the cache's): the pretraining curves,
    logged as they are measured or, for a cached encoder, from its history. Concurrent jobs with
    one config train it once (:func:`mart_dist.cache.ensure`)."""
    with mlflow_run(cfg.mlflow, cfg.run_root, cfg.model_dump(mode="json"), default_name="pretrain-scene-encoder") as run:
        log = _metric_logger(run)
        entry, built = encoder_entry(cfg), []

        def build(folder: Path) -> None:
            if (SHIPPED / entry.key / META_FILE).exists():
                _copy_shipped(entry.key, folder)
                built.append("shipped with the package, copied into the cache")
            else:
                _train(cfg, log, folder)
                built.append("trained now")

        path = cache.ensure(entry, build, remote=cfg.cache_uri)
        if built != ["trained now"]:
            _replay(path, cfg, log)
        how = built[0] if built else "cached (nothing trained)"
        print(f"scene encoder {path.name}: {how}, in {path}")  # the job's log
        if run is not None:
            import mlflow

            mlflow.set_tag("mart.scene_encoder", f"{path.name} ({how})")
            mlflow.log_artifact(str(path / CURVES_FILE))
            mlflow.log_artifact(str(path / META_FILE))
    if cfg.export_dir is None:
        return path
    target = Path(cfg.export_dir)
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(path, target, ignore=shutil.ignore_patterns(cache.MARKER))
    return target


def _metric_logger(run):
    def log(step: int, point: dict) -> None:
        if run is not None:
            import mlflow

            mlflow.log_metrics({k: float(v) for k, v in point.items() if k != "step"}, step=step)

    return log


def _replay(path: Path, cfg: SceneEncoderConfig, log) -> None:
    """A cached encoder's curves, and its quality on this run's benchmark memory (``current.*``)."""
    from ..retrieval.stage1.encoder import META_FILE as META
    from ..train.scene_encoder import memory_quality

    history = json.loads((path / META).read_text())["history"]
    for point in history:
        log(point["step"], point)
    memory = _benchmark_memory(cfg.eval_memory_dir)
    if memory:
        quality = memory_quality(load_stage1(path, cfg.images), memory)
        log(history[-1]["step"], {f"current.{k}": v for k, v in quality.items() if k != "n_queries"})


def _train(cfg: SceneEncoderConfig, log, folder: Path) -> None:
    import torch

    # the stream's planner is a Ray task at Ray's worker niceness: a trainer on every core of this
    # node starves it, and then waits at every chunk for it (py-spy: in ray.get)
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) - 1))
    try:
        _train_on(cfg, log, threads, folder)
    finally:
        torch.set_num_threads(threads)


def _train_on(cfg: SceneEncoderConfig, log, eval_threads: int, folder: Path) -> None:
    from ..ray_runtime import init_ray
    from ..train.scene_encoder import TrainSettings, Window, memory_quality, train_scene_encoder

    init_ray(cfg.ray)
    heldout_ref = expert_chunk.remote(cfg, "heldout")
    stream = _stream(cfg)
    shape = EncoderShape(view_px=7 * cfg.benchmark.tile_size, channels=tuple(cfg.channels), dim=cfg.dim, regions=cfg.regions)
    model = ViewEncoder(shape)
    heldout, _ = ray.get(heldout_ref)
    bench_memory = _benchmark_memory(cfg.eval_memory_dir)
    distractors = distractor_memory(cfg, max([*cfg.eval_distractors, *cfg.final_distractors], default=0))
    base, base_name = (bench_memory, "benchmark") if bench_memory else (heldout, "heldout")

    def evaluate(step: int) -> dict[str, float]:
        import torch

        train_threads = torch.get_num_threads()
        torch.set_num_threads(eval_threads)  # the next chunk is in flight already: the curves may take every core
        try:
            return curves_at(step)
        finally:
            torch.set_num_threads(train_threads)

    def curves_at(step: int) -> dict[str, float]:
        embedder = SceneEmbedder(model, cfg.images)
        curves = {"heldout": (heldout, [])}
        if bench_memory:
            curves["benchmark"] = (bench_memory, [])
        sizes = [*cfg.eval_distractors, *(cfg.final_distractors if step == cfg.steps else [])]
        curves.update({f"{base_name}:{n}": (base, distractors[:n]) for n in sizes})  # MLflow names take no +
        return {
            f"{name}.{k}": v
            for name, (memory, extra) in curves.items()
            for k, v in memory_quality(embedder, memory, distractors=extra).items()
            if k != "n_queries"
        }

    settings = TrainSettings(
        cfg.steps,
        cfg.batch_scenes,
        cfg.hard_negatives,
        cfg.lr,
        cfg.tau,
        cfg.eval_every,
        cfg.seed,
        cfg.train_views,
        cfg.steps_per_chunk,
        positives=cfg.positives,
        mined_negatives=cfg.mined_negatives,
        mine_every=cfg.mine_every,
        mine_bank_chunks=cfg.mine_bank_chunks,
    )
    untrained = {"step": 0, **evaluate(0)}
    log(0, untrained)
    bar = progress(total=cfg.steps, desc="scene encoder", unit="step")
    try:
        history = train_scene_encoder(
            model, stream, Window(cfg.window_chunks, cfg.mine_bank_chunks), settings, evaluate, log, bar
        )
    finally:
        bar.close()
    history = [untrained, *history]
    save_encoder(model, folder, cfg.identity(), history)  # the cache's private build folder: published by ensure
    plot_curves(history, folder / CURVES_FILE)


def distractor_memory(cfg: SceneEncoderConfig, n: int) -> list[Trajectory]:
    """The first ``n`` expert trajectories of generated homes of their own (chunks of ``benchmark``'s
    size at seeds no stream, held-out chunk or benchmark uses), built by Ray tasks once per
    rendering into ``<cache_dir>/distractors/<hash>/chunk-<i>/``, one cache entry per chunk
    (published as it lands, so an interrupted build resumes, and concurrent jobs build each chunk
    once). Chunk i is the same for every size: a larger ``n`` later adds the chunks it lacks."""
    if n == 0:
        return []
    per_chunk = cfg.benchmark.train_scenes * cfg.benchmark.tasks_per_scene
    chunks = -(-n // per_chunk) + 1  # one spare: the planner drops a task now and then
    entries = [distractor_entry(cfg, i) for i in range(chunks)]
    todo = [e for e in entries if not cache.published(e)]
    if todo:
        _build_chunks(cfg, todo)
    trajs = [t for e in entries for t in schemas.read_records("memory", e.path / CHUNK_FILE, Trajectory)]
    if len(trajs) < n:
        raise InputError(f"{entries[0].root}: {len(trajs)} distractor trajectories, eval_distractors asks for {n}")
    return trajs[:n]


CHUNK_FILE = "memory.parquet"  # in a distractor chunk's entry


def distractor_entry(cfg: SceneEncoderConfig, chunk: int) -> cache.Entry:
    rendering = cfg.benchmark.model_dump(mode="json", exclude={"seed"})
    return cache.Entry(
        Path(cfg.cache_dir) / DISTRACTORS / config_hash(rendering),
        f"chunk-{chunk:05d}",
        {"benchmark": rendering, "chunk": chunk},
        "distractor homes",
        "rerun the job that asked for distractors",
    )


def _build_chunks(cfg: SceneEncoderConfig, todo: list[cache.Entry]) -> None:
    """Ray tasks for the chunks whose locks this job gets at once, each published as it lands;
    then the chunks other jobs were building, waited for (or built here if their builder died)."""
    from ..ray_runtime import init_ray

    init_ray(cfg.ray)
    held: dict[str, ExitStack] = {}
    built: set[str] = set()
    bar = progress(total=len(todo), desc="distractor homes", unit="chunk")
    try:
        for entry in todo:
            stack = ExitStack()
            if stack.enter_context(cache.holding(entry, blocking=False)):
                held[entry.key] = stack
            else:
                stack.close()
        pending = {expert_chunk.remote(cfg, _chunk(e), DISTRACTORS): e for e in todo if e.key in held}
        while pending:
            (ref,), _ = ray.wait(list(pending))
            entry = pending.pop(ref)
            _write_chunk(entry, ray.get(ref)[0])
            cache.publish(entry, 0.0)
            held.pop(entry.key).close()  # the lock goes as soon as the chunk is there
            built.add(entry.key)
            bar.update(1)
    finally:
        for stack in held.values():
            stack.close()
    for entry in (e for e in todo if e.key not in built):  # another job was building it: wait, or build it if it died
        cache.ensure(entry, lambda _, e=entry: _write_chunk(e, ray.get(expert_chunk.remote(cfg, _chunk(e), DISTRACTORS))[0]))
        bar.update(1)
    bar.close()


def _chunk(entry: cache.Entry) -> int:
    return entry.identity["chunk"]


def _write_chunk(entry: cache.Entry, trajs: list[Trajectory]) -> None:
    schemas.write_records("memory", [_distractor(t, _chunk(entry)) for t in trajs], entry.staging / CHUNK_FILE)


def _distractor(t: Trajectory, chunk: int) -> Trajectory:
    """Every chunk names its homes train-scene0000...: keep them apart."""
    return replace(t, **{f: f"{DISTRACTORS}{chunk}/{getattr(t, f)}" for f in ("scene_id", "task_id", "traj_id")})


def _stream(cfg: SceneEncoderConfig) -> Iterator[list]:
    """Chunk after chunk, the next one always in flight while the driver trains on the last; the
    first is asked for now (beside the held-out chunk), not when training starts."""
    return _chunks(cfg, expert_chunk.remote(cfg, 0))


def _chunks(cfg: SceneEncoderConfig, pending) -> Iterator[list]:
    from ..train.scene_encoder import samples

    view_px = 7 * cfg.benchmark.tile_size
    index = 0
    while True:
        trajs, targets = ray.get(pending)
        pending = expert_chunk.remote(cfg, index + 1)
        chunk = samples(trajs, targets, cfg.images, view_px)
        for s in chunk:  # every chunk names its homes train-scene0000...: keep them apart
            s.scene_id = f"chunk{index}/{s.scene_id}"
        index += 1
        yield chunk


def _benchmark_memory(memory_dir: Path | None) -> list[Trajectory]:
    if memory_dir is None:
        return []
    return schemas.read_records("memory", Path(memory_dir) / "memory" / "train.parquet", Trajectory)


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    trained = [h for h in history if "loss" in h]
    ax1.plot([h["step"] for h in trained], [h["loss"] for h in trained], marker="o")
    ax1.set_xlabel("step")
    ax1.set_ylabel("InfoNCE loss (train batches)")
    names = {"heldout": "held-out homes", "benchmark": "benchmark train memory"}
    keys = sorted({k for h in history for k in h if k.endswith((".top1_same_scene", ".recall_at_8"))})
    for key in keys:  # every memory's curves; a size scored only at the last point shows as a point
        memory, metric = key.rsplit(".", 1)
        base, _, extra = memory.partition(":")
        label = f"{names.get(base, base)}{f' +{int(extra):,} distractors' if extra else ''}: "
        label += "top-1 same home" if metric == "top1_same_scene" else "recall@8"
        points = [(h["step"], h[key]) for h in history if key in h]
        ax2.plot(*zip(*points), marker="o", ls="-" if metric == "top1_same_scene" else "--", label=label)
    ax2.set_xlabel("step")
    ax2.set_ylim(0, 1)
    ax2.legend(fontsize=7)
    ax2.set_title("scene encoder pretraining (novel_task queries)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
