"""Job ``train-retriever``: checks the data, builds the base model if local, runs Ray Train.

Layout of ``output_dir``::

    base_model/          the local tiny LLaVA (when model.model_name_or_path is null)
    ray_train/           Ray Train's run (checkpoints); a restart after a lost worker or node
                         (distributed.max_failures) and a rerun resume from the latest
    scorer/              the final adapter + score head + processor (load with load_scorer)
    mlflow_run_id.txt    the MLflow run of this training (also in scorer/)
    learning_curve.png   validation metrics per epoch, with the baselines
"""

from __future__ import annotations

import json
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path

from .. import profiling, schemas
from ..config import TrainRetrieverConfig
from ..console import progress
from ..errors import InputError, JobFailed
from ..profiling import phase
from ..records import Task, Trajectory
from ..retrieval.data import DataError, deployment_groups, training_data
from ..retrieval.prompting import PLAIN_QUESTION, load_template
from ..retrieval.scorer import init_base, make_portable
from ..retrieval.stage1.encoder import stage1_prior
from ..tracking import create_run, log_once
from ..train.loop import (
    FAILURE_FILE,
    HISTORY_FILE,
    SELECTED_DIR,
    SELECTED_FILE,
    best_epoch,
    evaluate,
    read_history,
    read_resumes,
    train_in_process,
)

RUN_ID_FILE = "mlflow_run_id.txt"
DEPLOYMENT_KEYS = tuple(
    f"val_{p}_top1_{k}" for p in ("with_own", "novel_task") for k in ("same_scene", "saw_target", "probed_sr")
)
BAR_KEYS = ("train_loss", "val_decisive_acc", "val_novel_task_top1_same_scene")
HISTORY_KEYS = (
    "train_loss",
    "val_bt_loss",
    "val_pair_acc",
    "val_decisive_acc",
    "val_top1_regret",
    "val_trap_acc",
    "items_per_s",
    "prior_weight",
    "val_pick_sr",
    "val_with_own_pick_sr",
    "val_novel_task_pick_sr",
    *DEPLOYMENT_KEYS,
)


class TrainingFailed(JobFailed):
    """A worker failed (a non-finite loss, a bad batch...); checkpoints so far are kept."""


def base_model_path(cfg: TrainRetrieverConfig, texts: list[str]) -> str:
    if cfg.model.model_name_or_path:
        return cfg.model.model_name_or_path
    pretrained = init_base(cfg.model)
    if pretrained:  # the pretrained scorer's base: the same tokenizer and architecture
        return pretrained
    if cfg.model.backbone == "text_fusion":  # the package's all-MiniLM-L6-v2: nothing to build
        from ..retrieval.fusion import SHIPPED_TOWER

        return SHIPPED_TOWER
    out = (Path(cfg.output_dir) / "base_model").resolve()
    if not (out / "config.json").exists():
        from ..retrieval.local_model import build_local_model

        build_local_model(out, texts, cfg.model.local, cfg.model.backbone)
    return str(out)


def _mlflow_run(cfg: TrainRetrieverConfig) -> dict | None:
    """The training's MLflow run (a rerun reopens it); params are the whole config."""
    out = Path(cfg.output_dir)
    ref = create_run(cfg.mlflow, out.parent, cfg.model_dump(mode="json"), f"train-{out.name}", resume_file=out / RUN_ID_FILE)
    return {"uri": ref.uri, "run_id": ref.run_id} if ref else None


def similarity_baseline(val, deploy, decisive_margin: float) -> dict[str, float]:
    from ..retrieval.similarity import text_cosine
    from ..train.loop import deployment_metrics

    scores = text_cosine([g.instruction for g in val], [g.ref_instructions for g in val])
    out = evaluate(scores, val, decisive_margin)
    if deploy:
        out.update(deployment_metrics(text_cosine([g.instruction for g in deploy], [g.ref_instructions for g in deploy]), deploy))
    return out


def train_retriever(cfg: TrainRetrieverConfig) -> dict:
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig, TrainingFailedError
    from ray.train.torch import TorchConfig, TorchTrainer

    # workers run elsewhere (another cwd, another node): give them absolute paths
    cfg = cfg.model_copy(update={k: Path(getattr(cfg, k)).resolve() for k in ("memory_dir", "collect_dir", "output_dir")})
    starts = {k: Path(getattr(cfg.model, k)).resolve() for k in ("init_from", "warm_start") if getattr(cfg.model, k) is not None}
    cfg = cfg.model_copy(
        update={
            "model": cfg.model.model_copy(update=starts),
            "extra_collect_dirs": [Path(d).resolve() for d in cfg.extra_collect_dirs],
            "scene_encoder": Path(cfg.scene_encoder).resolve() if cfg.scene_encoder is not None else None,
        }
    )
    load_template(cfg.model.template)  # a bad template name fails here, not in a worker
    with phase("data"):
        train, val, _ = training_data(cfg, stage1_prior(cfg))
    if not train or not any(g.pairs for g in train):
        raise DataError(f"{cfg.collect_dir}: no training pairs after the scene split")
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = [p.text for g in train + val for p in g.prompts] + [load_template(cfg.model.template).header, PLAIN_QUESTION]
    base = base_model_path(cfg, texts)
    if cfg.similarity_baseline:
        baseline = similarity_baseline(val, deployment_groups(cfg.memory_dir, None, val, cfg.model), cfg.optim.decisive_margin)
    else:
        baseline = {}
    run = _mlflow_run(cfg)
    if run and baseline:
        from mlflow import MlflowClient

        log_once(MlflowClient(run["uri"]), run["run_id"], {f"text_sim_{k}": v for k, v in baseline.items()}, 0)
    d = cfg.distributed
    failure = out / FAILURE_FILE
    failure.unlink(missing_ok=True)
    loop_config = {"cfg": cfg.model_dump(mode="json"), "base_model": base, "mlflow": run}
    if in_process(cfg, len(train)):
        storage = _checkpoint_storage(cfg).rstrip("/") + "/in_process"
        with _epoch_bar(storage, cfg.optim.epochs), phase("in-process fit"):
            latest = train_in_process(loop_config, storage, threads=max(int(d.cpus_per_worker), 1))
        _raise_recorded_failure(failure, cfg)
        with latest.as_directory() as ckpt:
            return _finish(cfg, out, run, baseline, base, train, val, Path(ckpt), {}, "in-process fit")
    from ..ray_runtime import init_ray

    init_ray(cfg.ray)
    trainer = TorchTrainer(
        _train_loop_entry,
        train_loop_config=loop_config,
        scaling_config=ScalingConfig(
            num_workers=d.num_workers, use_gpu=d.use_gpu, resources_per_worker={"CPU": d.cpus_per_worker}
        ),
        run_config=RunConfig(
            name="train",
            storage_path=_checkpoint_storage(cfg),
            checkpoint_config=CheckpointConfig(num_to_keep=2),
            failure_config=FailureConfig(max_failures=d.max_failures),
        ),
        torch_config=TorchConfig(backend="nccl" if d.use_gpu else "gloo"),
    )
    try:
        with _epoch_bar(_checkpoint_storage(cfg).rstrip("/") + "/train", cfg.optim.epochs), phase("Ray Train fit"):
            result = trainer.fit()
        _raise_recorded_failure(failure, cfg)
    except TrainingFailedError as e:
        from ray.exceptions import RayActorError

        cause = worker_cause(e)
        if isinstance(cause, RayActorError):  # workers or nodes kept being lost: infrastructure, not a bug
            raise TrainingFailed(
                f"training failed after {d.max_failures} restarts (distributed.max_failures): {type(cause).__name__}: "
                f"{cause} (checkpoints kept in {_checkpoint_storage(cfg)}; a rerun resumes)"
            ) from None
        raise  # a bug: Ray's error carries the worker's traceback
    with result.checkpoint.as_directory() as ckpt:
        return _finish(cfg, out, run, baseline, base, train, val, Path(ckpt), result.metrics or {}, "Ray Train fit")


def in_process(cfg: TrainRetrieverConfig, train_tasks: int) -> bool:
    """Whether the training runs in the driver's process (``distributed.in_process_below``)."""
    d = cfg.distributed
    return train_tasks < d.in_process_below and d.strategy == "ddp" and not d.use_gpu


def _finish(cfg, out: Path, run, baseline, base: str, train, val, ckpt: Path, metrics: dict, fit: str) -> dict:
    """The scorer kept from the final checkpoint ``ckpt``, the summary, the curve and the MLflow model."""
    final = out / "scorer"
    if final.exists():
        shutil.rmtree(final)
    chosen = selected_scorer(cfg, read_history(ckpt)) or ckpt / "scorer"
    shutil.copytree(chosen, final)
    make_portable(final)  # the run folder may move: its local paths relative to the scorer
    epochs = read_history(ckpt)  # rank 0's metrics of every epoch, carried across resumes
    # of the fit's time, rank 0's training steps (the rest: workers' start-up, validation, checkpoints)
    profiling.add(f"{fit}/training steps", sum(e.get("train_seconds", 0.0) for e in epochs))
    resumes = read_resumes(ckpt)
    history = {k: [(int(e["epoch"]), e[k]) for e in epochs if k in e] for k in HISTORY_KEYS}
    last = {**metrics, **(epochs[-1] if epochs else {})}
    summary = {"train_tasks": len(train), "val_tasks": len(val), "base_model": base, "final": last, "text_similarity": baseline}
    summary["resumed_from_epochs"] = resumes  # restarts after a lost worker or node, and reruns
    if (final / SELECTED_FILE).exists():  # optim.select: which epoch's scorer this is
        summary["selected"] = json.loads((final / SELECTED_FILE).read_text())
    if run:
        (final / RUN_ID_FILE).write_text(run["run_id"])
        summary["mlflow_run_id"] = run["run_id"]
    summary["history"] = history  # per key: (epoch, value), epoch 0 the untrained scorer
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    chosen = summary.get("selected", {}).get("epoch")
    plot = _plot(history, baseline, out / "learning_curve.png", chosen) if history else None
    if run:
        from mlflow import MlflowClient

        from ..retrieval.registry import log_scorer

        client = MlflowClient(run["uri"])
        summary["model_uri"] = log_scorer(run["run_id"], run["uri"], final, _example_query(cfg))
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        if plot:
            client.log_artifact(run["run_id"], str(plot))
        client.set_terminated(run["run_id"])
    return summary


def _example_query(cfg: TrainRetrieverConfig) -> tuple:
    """The logged model's input example: a memory task's o_1 and two references."""
    memory = schemas.read_records("memory", Path(cfg.memory_dir) / "memory" / "train.parquet", Trajectory)[:2]
    tasks = {t.task_id: t for t in schemas.read_records("tasks", Path(cfg.memory_dir) / "tasks" / "train.parquet", Task)}
    first = memory[0].steps[0]
    return tasks[memory[0].task_id], first.feedback, first.image, memory


def selected_scorer(cfg: TrainRetrieverConfig, history: list[dict]) -> Path | None:
    """``optim.select``: the scorer of the best epoch in ``history`` (None: keep the last one)."""
    if cfg.optim.select == "last":
        return None
    chosen = Path(cfg.output_dir) / SELECTED_DIR
    meta = json.loads((chosen / SELECTED_FILE).read_text()) if (chosen / SELECTED_FILE).exists() else {}
    best = best_epoch(history, cfg.optim.select)
    if best is None:  # the metric was never measured (e.g. no top-1 with a collected SR): the last epoch
        print(f"optim.select: {cfg.optim.select} is NaN at every epoch; the last epoch's scorer is kept")
        return None
    if meta.get("epoch") != best:
        raise TrainingFailed(f"{chosen}: holds epoch {meta.get('epoch')}, but the best {cfg.optim.select} is epoch {best}")
    return chosen


def _raise_recorded_failure(path: Path, cfg: TrainRetrieverConfig) -> None:
    """The failure the workers recorded instead of raising (Ray Train would restart them into it)."""
    if not path.exists():
        return
    failure = json.loads(path.read_text())
    path.unlink()
    if failure["kind"] == "input":
        raise InputError(failure["error"])
    raise TrainingFailed(f"training failed: {failure['error']} (checkpoints kept in {_checkpoint_storage(cfg)})")


@contextmanager
def _epoch_bar(storage: str, epochs: int):
    """A progress bar over epochs, fed by the history in each new checkpoint (a local storage path;
    with s3:// or gs:// storage there is no bar)."""
    if "://" in storage:
        yield
        return
    storage = Path(storage)
    bar = progress(total=epochs, desc="training", unit="epoch")
    stop = threading.Event()

    def poll():
        seen = ""
        while not stop.wait(2.0):
            found = sorted(storage.glob("checkpoint_*/" + HISTORY_FILE), key=lambda p: p.stat().st_mtime)
            if found and str(found[-1]) != seen:
                seen, last = str(found[-1]), (read_history(found[-1].parent) or [{}])[-1]
                bar.n = int(last.get("epoch", bar.n))
                bar.set_postfix({k.removeprefix("val_"): f"{last[k]:.3f}" for k in BAR_KEYS if k in last}, refresh=True)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        bar.close()


def _checkpoint_storage(cfg: TrainRetrieverConfig) -> str:
    return cfg.checkpoint_storage or str((Path(cfg.output_dir) / "ray_train").resolve())


def _train_loop_entry(config):
    from ..train.loop import train_loop

    train_loop(config)


def _plot(history, baseline, path: Path, selected: int | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 6, figsize=(25, 3.6))
    panels = [
        (
            ("val_with_own_pick_sr", "val_novel_task_pick_sr"),
            "measured SR of the pick among the rolled-out\ncandidates (val_pick_sr's two protocols)",
        ),
        (("val_novel_task_top1_probed_sr",), "probed SR of the top-1, whole val memory\n(novel_task)"),
        (("val_decisive_acc",), "decisive-pair accuracy"),
        (("train_loss",), "train BT loss"),
        (("val_novel_task_top1_same_scene",), "top-1 same scene, whole val memory\n(novel_task)"),
        (("val_with_own_top1_same_scene",), "top-1 same scene, whole val memory\n(with_own)"),
    ]
    for ax, (keys, title) in zip(axes, panels):
        for key in keys:
            pts = history.get(key, [])
            if pts:
                label = "MART scorer" if len(keys) == 1 else key.removeprefix("val_").removesuffix("_pick_sr")
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=label)
            if key in baseline:
                ax.axhline(baseline[key], color="tab:red", linestyle="--", label="text similarity (MiniLM)")
        if selected is not None:
            ax.axvline(selected, color="tab:green", linestyle=":", label=f"kept (optim.select): epoch {selected}")
        ax.set_xlabel("epoch (0 = untrained)")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def worker_cause(e: BaseException) -> BaseException | None:
    """The first failed worker's own exception (Ray Train's ``WorkerGroupError.worker_failures``;
    a ``RayTaskError`` there is unwrapped to its cause)."""
    failures = getattr(e, "worker_failures", None) or {}
    for rank in sorted(failures):
        return getattr(failures[rank], "cause", None) or failures[rank]
    return None


def format_summary(summary: dict) -> str:
    lines = [f"train tasks {summary['train_tasks']}, validation tasks {summary['val_tasks']} (unseen scenes)"]
    h = summary.get("history", {})
    if h.get("val_decisive_acc"):
        lines.append(
            f"{'epoch':>5} {'train loss':>10} {'val loss':>9} {'pair acc':>9} {'decisive':>9} {'regret':>7} {'trap':>6} "
            f"{'top1 same scene (novel_task)':>28}"
        )
        rows = {k: dict(v) for k, v in h.items()}
        for ep in sorted(rows["val_decisive_acc"]):
            lines.append(
                f"{ep:>5} {rows['train_loss'].get(ep, float('nan')):>10.4f} {rows['val_bt_loss'].get(ep, float('nan')):>9.4f} "
                f"{rows['val_pair_acc'].get(ep, float('nan')):>9.3f} {rows['val_decisive_acc'][ep]:>9.3f} "
                f"{rows['val_top1_regret'].get(ep, float('nan')):>7.3f} {rows['val_trap_acc'].get(ep, float('nan')):>6.3f} "
                f"{rows.get('val_novel_task_top1_same_scene', {}).get(ep, float('nan')):>28.3f}"
            )
    b = summary.get("text_similarity") or {}
    if b:
        lines.append(
            f"text similarity (MiniLM cosine): pair acc {b['val_pair_acc']:.3f}, decisive {b['val_decisive_acc']:.3f}, "
            f"regret {b['val_top1_regret']:.3f}, trap {b['val_trap_acc']:.3f}, "
            f"top-1 same scene (novel_task) {b.get('val_novel_task_top1_same_scene', float('nan')):.3f}"
        )
    if "selected" in summary:
        sel = summary["selected"]
        lines.append(f"kept: epoch {sel['epoch']}, the best {sel['metric']} ({sel['value']:.3f}; epoch 0 = untrained)")
    if "mlflow_run_id" in summary:
        lines.append(f"MLflow run {summary['mlflow_run_id']}")
    return "\n".join(lines)
