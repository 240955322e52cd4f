"""The per-worker training loop (Ray Train), the evaluation metrics, and checkpoints. The same
loop runs every rank in one process for a small run (:func:`train_in_process`), equal to the
worker group's run.

Every worker loads the same groups and takes its shard of the train tasks each epoch; shards are
padded to the same number of steps so that DDP/DeepSpeed collectives stay in lockstep. Rank 0
evaluates the validation scenes after every epoch (and once before training: the untrained
scorer), logs to MLflow, and reports metrics plus a checkpoint to Ray Train (once per epoch:
each report costs ~2 s here).

Failures: Ray Train restarts the worker group after a worker or node failure
(``distributed.max_failures``), and every rank resumes from the latest checkpoint, including its
own torch RNG state, so a restarted training equals an uninterrupted one. An epoch redone after a
restart is not logged to MLflow twice. A failure that a restart would only repeat (a non-finite
loss, bad input data) is not raised to Ray Train: rank 0 writes it to ``FAILURE_FILE`` in the
output dir, the workers end, and the driver raises it.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import TrainRetrieverConfig
from ..retrieval.data import Group, deployment_groups, encode, training_data
from ..retrieval.scorer import BTScorer, build_scorer, freeze_unused, save_scorer
from ..retrieval.stage1.encoder import stage1_prior
from .losses import bt_loss, gather_pairs

STATE_FILE = "train_state.pt"
HISTORY_FILE = "history.json"  # in every checkpoint: rank 0's metrics of each epoch so far (epoch 0 = untrained)
RESUMES_FILE = "resumes.json"  # in every checkpoint: the epochs this training resumed from (a restart, a rerun)
FAILURE_FILE = "training_failed.json"  # in output_dir: a failure that restarting would repeat
SELECTED_DIR = "selected_scorer"  # in output_dir with optim.select: the best epoch's scorer (SELECTED_FILE says which)
SELECTED_FILE = "selected.json"


class NonFiniteLoss(FloatingPointError):
    pass


def evaluate(scores: list[np.ndarray], groups: list[Group], decisive_margin: float) -> dict[str, float]:
    """Validation BT loss, pairwise accuracy (all / decisive pairs) and top-1 regret.

    Top-1 regret of a task = max SR over its references - SR of the top-scored reference.
    A tie in score counts as half right. ``val_trap_acc`` is the accuracy on pairs of a
    same-scene reference against an other-scene reference with the task's own instruction.
    """
    losses, right, dec_right, dec_n, regrets, trap_right = [], [], [], 0, [], []
    for s, g in zip(scores, groups):
        traps = g.trap_pairs() if g.ref_scenes else [False] * len(g.pairs)
        for (w, l_), m, trap in zip(g.pairs, g.margins(), traps):
            d = float(s[w] - s[l_])
            losses.append(float(np.logaddexp(0.0, -d)))
            ok = 1.0 if d > 0 else 0.5 if d == 0 else 0.0
            right.append(ok)
            if m >= decisive_margin - 1e-9:
                dec_right.append(ok)
                dec_n += 1
            if trap:
                trap_right.append(ok)
        regrets.append(max(g.srs) - g.srs[int(np.argmax(s))])
    picks = picked_srs(scores, groups)
    return {
        **picks,
        "val_bt_loss": float(np.mean(losses)),
        "val_pair_acc": float(np.mean(right)),
        "val_decisive_acc": float(np.mean(dec_right)) if dec_right else float("nan"),
        "val_top1_regret": float(np.mean(regrets)),
        "val_pairs": float(len(right)),
        "val_decisive_pairs": float(dec_n),
        # pairs of a same-scene reference vs another scene's reference with the same instruction
        "val_trap_acc": float(np.mean(trap_right)) if trap_right else float("nan"),
        "val_trap_pairs": float(len(trap_right)),
    }


def calibrate_prior_weight(model: BTScorer, processor, train: list[Group], max_length: int) -> float:
    """Set the stage-1 weight ``a`` to the value that fits the training pairs best with the rest of
    the score held as it is: ``a* = argmin_a sum_pairs softplus(-(d_head + a * d_prior))``, a convex
    function of ``a``, searched on a grid from 0 to twice the start. Stage 1's logit is 1/tau times a
    cosine and is over-confident as a Bradley-Terry score (at ``a = 1`` the loss is above ln 2); at
    ``a*`` it is calibrated, so the head's first gradients follow what stage 1 gets wrong, not its
    scale. The ranking of the untrained scorer does not change (a positive ``a``)."""
    start = float(model.prior_weight.detach())
    full = score_groups(model, processor, train, max_length)
    d_head, d_prior = [], []
    for s, g in zip(full, train):
        head = s - start * np.asarray(g.prior)
        for w, lo in g.pairs:
            d_head.append(head[w] - head[lo])
            d_prior.append(g.prior[w] - g.prior[lo])
    d_head, d_prior = np.asarray(d_head), np.asarray(d_prior)
    grid = np.linspace(0.0, 2.0 * max(start, 1e-3), 401)[1:]
    losses = [float(np.logaddexp(0.0, -(d_head + a * d_prior)).mean()) for a in grid]
    best = float(grid[int(np.argmin(losses))])
    with torch.no_grad():
        model.prior_weight.fill_(best)
    model.train()
    return best


def picked_srs(scores: list[np.ndarray], groups: list[Group]) -> dict[str, float]:
    """The measured SR of the scorer's pick among each task's rolled-out candidates, under both
    protocols (novel_task: the task's own trajectory left out): every task with a candidate counts,
    so the untrained scorer's (stage 1's) order is judged on the same tasks. ``val_pick_sr`` is the
    mean of the two protocols."""
    out = {}
    for protocol in ("with_own", "novel_task"):
        srs = []
        for s, g in zip(scores, groups):
            keep = [i for i in range(len(s)) if protocol == "with_own" or not (g.own and g.own[i])]
            if keep:
                srs.append(g.srs[max(keep, key=lambda i: (s[i], -i))])
        out[f"val_{protocol}_pick_sr"] = float(np.mean(srs)) if srs else math.nan
    out["val_pick_sr"] = float(np.mean([out["val_with_own_pick_sr"], out["val_novel_task_pick_sr"]]))
    return out


def deployment_metrics(scores: list[np.ndarray], groups: list[Group]) -> dict[str, float]:
    """Each validation task ranks the whole validation memory, as retrieval does, under both memory
    protocols (with_own; novel_task: its own trajectory removed). Per protocol: the share of tasks
    whose top-1 is from the task's scene, whose top-1 saw a target (same scene), the probed SR of
    the top-1 where it was measured; and the own trajectory's mean rank (0 = top) under with_own."""
    out: dict[str, float] = {}
    for protocol in ("with_own", "novel_task"):
        same, seen, sr = [], [], []
        for s, g in zip(scores, groups):
            keep = [i for i in range(len(s)) if protocol == "with_own" or not g.own[i]]
            top = max(keep, key=lambda i: (s[i], -i))
            same.append(g.ref_scenes[top] == g.scene_id)
            seen.append(g.seen_target[top])
            if not math.isnan(g.srs[top]):
                sr.append(g.srs[top])
        out[f"val_{protocol}_top1_same_scene"] = float(np.mean(same)) if same else math.nan
        out[f"val_{protocol}_top1_saw_target"] = float(np.mean(seen)) if seen else math.nan
        out[f"val_{protocol}_top1_probed_sr"] = float(np.mean(sr)) if sr else math.nan
        out[f"val_{protocol}_top1_probed_share"] = len(sr) / max(len(groups), 1)
    ranks = [int((s > s[g.own.index(True)]).sum()) for s, g in zip(scores, groups) if True in g.own]
    out["val_own_rank"] = float(np.mean(ranks)) if ranks else math.nan
    return out


@torch.no_grad()
def score_groups(model: BTScorer, processor, groups: list[Group], max_length: int, batch: int = 32) -> list[np.ndarray]:
    model.eval()
    flat = [p for g in groups for p in g.prompts]
    prior = [x for g in groups for x in g.prior]
    out = np.empty(len(flat), dtype=np.float64)
    for i in range(0, len(flat), batch):
        enc = encode(processor, flat[i : i + batch], max_length, prior[i : i + batch], model.eye)
        out[i : i + batch] = model(**enc).float().cpu().numpy()
    scores, k = [], 0
    for g in groups:
        scores.append(out[k : k + len(g.prompts)])
        k += len(g.prompts)
    return scores


def batch_loss(
    model, processor, groups: list[Group], cfg: TrainRetrieverConfig, reduction: str = "mean"
) -> tuple[torch.Tensor, int]:
    """Loss of one batch of tasks (mean or sum over its pairs) and the number of sequences the model ran."""
    o, max_len = cfg.optim, cfg.model.max_length
    eye = getattr(model, "module", model).eye  # under DDP / DeepSpeed, the wrapped scorer's
    if o.loss == "listwise":
        enc = encode(processor, [p for g in groups for p in g.prompts], max_len, [x for g in groups for x in g.prior], eye)
        flat = model(**enc)
        scores, k = [], 0
        for g in groups:
            scores.append(flat[k : k + len(g.prompts)])
            k += len(g.prompts)
        s_w, s_l = gather_pairs(scores, [g.pairs for g in groups])
        n = len(flat)
    else:
        # chosen items, then rejected ones: one call over both sides (DDP wants one forward per
        # backward); still 2 sequences per pair
        items = [(g, p[side]) for side in (0, 1) for g in groups for p in g.pairs]
        prior = [g.prior[i] for g, i in items if g.prior]
        both = model(**encode(processor, [g.prompts[i] for g, i in items], max_len, prior, eye))
        half = len(items) // 2
        s_w, s_l = both[:half], both[half:]
        n = len(items)
    margins = torch.tensor([m for g in groups for m in g.margins()], dtype=s_w.dtype) * o.margin_scale
    return bt_loss(s_w, s_l, margins if o.margin_scale else None, o.center_rewards_coefficient, reduction), n


def _trainable(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().cpu().clone() for n, p in model.named_parameters() if p.requires_grad}


def _param_groups(model: BTScorer, cfg: TrainRetrieverConfig) -> list[dict]:
    projector = {id(p) for p in model.projector().parameters()}
    main = [p for p in model.parameters() if p.requires_grad and id(p) not in projector]
    proj = [p for p in model.parameters() if p.requires_grad and id(p) in projector]
    groups = [{"params": main, "lr": cfg.optim.lr}]
    if proj:
        groups.append({"params": proj, "lr": cfg.optim.projector_lr or cfg.optim.lr})
    return groups


def deepspeed_config(cfg: TrainRetrieverConfig) -> dict[str, Any]:
    return {
        "train_micro_batch_size_per_gpu": cfg.optim.tasks_per_batch,
        "gradient_accumulation_steps": 1,
        "gradient_clipping": cfg.optim.max_grad_norm,
        "zero_optimization": {"stage": cfg.distributed.zero_stage},
        "bf16": {"enabled": cfg.model.dtype == "bfloat16"},
        "zero_allow_untested_optimizer": True,
    }


def train_loop(config: dict[str, Any]) -> None:
    """One Ray Train worker: its own rank of the run."""
    import ray.train

    ctx = ray.train.get_context()
    _run_recording_failures(config, Ranks([ctx.get_world_rank()], ctx.get_world_size(), ray.train))


def train_in_process(config: dict[str, Any], storage: str, threads: int):
    """Every rank of a ``distributed.num_workers``-rank DDP run, one after the other in this process,
    with ``threads`` torch threads (a Ray worker's): no worker group to start. Each step runs each
    rank's batch on its own torch RNG state and sums the ranks' gradients scaled by 1/world, in rank
    order, as DDP's all-reduce does; so the run equals the distributed one. Checkpoints go to
    ``storage`` (a folder or URI; a rerun resumes from the latest); returns the latest."""
    session = LocalSession(storage)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        world = TrainRetrieverConfig.model_validate(config["cfg"]).distributed.num_workers
        _run_recording_failures(config, Ranks(list(range(world)), world, session))
    finally:
        torch.set_num_threads(before)
    return session.get_checkpoint()


def _run_recording_failures(config: dict[str, Any], ranks: Ranks) -> None:
    from ..errors import InputError

    try:
        _train(config, ranks)
    except (NonFiniteLoss, InputError) as e:  # on every rank at once (all-reduced check, the same data)
        if 0 in ranks.mine:
            kind = "input" if isinstance(e, InputError) else "diverged"
            failure = {"kind": kind, "error": f"{type(e).__name__}: {e}"}
            (Path(config["cfg"]["output_dir"]) / FAILURE_FILE).write_text(json.dumps(failure))


class Ranks:
    """The ranks this process runs (one under Ray Train, all of them in-process), the world size,
    and the session that takes reports and gives the checkpoint to resume from (``ray.train`` or a
    :class:`LocalSession`). Collectives cross processes only when there is more than one."""

    def __init__(self, mine: list[int], world: int, session):
        self.mine, self.world, self.session = mine, world, session
        self.across = world > len(mine)  # other ranks live in other processes
        self.rng: dict[int, torch.Tensor] = {}

    def global_sum(self, values: list[float]) -> float:
        """The sum over every rank of each local rank's value (``values`` in ``mine``'s order)."""
        t = torch.tensor([sum(float(v) for v in values)], dtype=torch.float64)
        if self.across:
            torch.distributed.all_reduce(t)
        return float(t.item())

    def any_true(self, flag: bool) -> bool:
        bad = torch.tensor([1.0 if flag else 0.0])
        if self.across:
            torch.distributed.all_reduce(bad)
        return bool(bad.item())

    def start_rng(self) -> None:
        self.rng = {r: torch.get_rng_state() for r in self.mine}

    @contextlib.contextmanager
    def on(self, rank: int):
        """Runs on ``rank``'s torch RNG stream (LoRA dropout), as if in its own process."""
        torch.set_rng_state(self.rng[rank])
        try:
            yield
        finally:
            self.rng[rank] = torch.get_rng_state()

    def rng_states(self) -> list[torch.Tensor]:
        """Every rank's torch RNG state, by rank (across processes a collective: every rank calls it)."""
        if not self.across:
            return [self.rng[r] for r in range(self.world)]
        states: list = [None] * self.world
        torch.distributed.all_gather_object(states, self.rng[self.mine[0]])
        return states


class LocalSession:
    """What ``ray.train`` gives a worker (``report``, ``get_checkpoint``), for the in-process run:
    each reported checkpoint is copied to ``<storage>/checkpoint_<epoch>`` (a temp folder, then a
    move) and the two latest are kept, as ``CheckpointConfig(num_to_keep=2)`` does. ``storage`` is
    a folder or a URI pyarrow's filesystems take (``s3://``, ``gs://``, ``file://``), as Ray Train's."""

    class Checkpoint:  # what report() takes, as ``ray.train.Checkpoint.from_directory`` makes it
        from_directory = staticmethod(Path)

    def __init__(self, storage: str):
        from pyarrow import fs

        if "://" in storage:
            self.fs, self.root = fs.FileSystem.from_uri(storage)
        else:
            self.fs, self.root = fs.LocalFileSystem(), str(Path(storage).resolve())

    def _all(self) -> list[str]:
        from pyarrow import fs

        found = self.fs.get_file_info(fs.FileSelector(self.root, allow_not_found=True))
        return sorted(i.path for i in found if i.type == fs.FileType.Directory and _CHECKPOINT.fullmatch(i.base_name))

    def get_checkpoint(self):
        found = self._all()
        return _StoredCheckpoint(self.fs, found[-1]) if found else None

    def report(self, metrics: dict, checkpoint: Path | None = None) -> None:
        from pyarrow import fs

        if checkpoint is None:
            return
        epoch = int(metrics["epoch"])
        tmp, final = f"{self.root}/.checkpoint_{epoch:06d}.tmp", f"{self.root}/checkpoint_{epoch:06d}"
        for old in (tmp, final):
            if self.fs.get_file_info(old).type != fs.FileType.NotFound:
                self.fs.delete_dir(old)
        self.fs.create_dir(tmp)
        fs.copy_files(str(checkpoint), tmp, source_filesystem=fs.LocalFileSystem(), destination_filesystem=self.fs)
        self.fs.move(tmp, final)
        for old in self._all()[:-2]:
            self.fs.delete_dir(old)


_CHECKPOINT = re.compile(r"checkpoint_\d+")


class _StoredCheckpoint:
    """A checkpoint in a :class:`LocalSession`'s storage; ``as_directory`` gives a local folder."""

    def __init__(self, filesystem, path: str):
        self.fs, self.path = filesystem, path

    @contextlib.contextmanager
    def as_directory(self):
        from pyarrow import fs

        if isinstance(self.fs, fs.LocalFileSystem):
            yield self.path
            return
        with tempfile.TemporaryDirectory() as d:
            fs.copy_files(self.path, d, source_filesystem=self.fs, destination_filesystem=fs.LocalFileSystem())
            yield d


def _train(config: dict[str, Any], ranks: Ranks) -> None:
    cfg = TrainRetrieverConfig.model_validate(config["cfg"])
    world, lead = ranks.world, 0 in ranks.mine  # lead: this process runs rank 0 (validation, logs, checkpoints)
    torch.manual_seed(cfg.optim.seed)
    prior = stage1_prior(cfg)
    train, val, starts = training_data(cfg, prior)
    model, processor = build_scorer(config["base_model"], cfg.model, cfg.scene_encoder)
    first = encode(processor, train[0].prompts, cfg.model.max_length, train[0].prior, model.eye)
    freeze_unused(model, first)  # identical on every rank
    if cfg.optim.calibrate_prior and model.prior_weight is not None:
        calibrate_prior_weight(model, processor, train, cfg.model.max_length)  # the same on every rank: all of train
    optimizer = torch.optim.AdamW(_param_groups(model, cfg), weight_decay=cfg.optim.weight_decay)
    per_rank = math.ceil(len(train) / world)
    steps_per_epoch = math.ceil(per_rank / cfg.optim.tasks_per_batch)
    total = steps_per_epoch * cfg.optim.epochs
    from transformers import get_scheduler

    scheduler = get_scheduler(
        cfg.optim.scheduler if cfg.optim.scheduler != "constant" else "constant_with_warmup",
        optimizer,
        num_warmup_steps=math.ceil(cfg.optim.warmup_ratio * total),
        num_training_steps=total,
    )
    start_epoch, step, history, resumes = _restore(model, optimizer, scheduler, cfg, ranks)
    engine = None
    if cfg.distributed.strategy == "deepspeed":
        import deepspeed

        engine, optimizer, _, scheduler = deepspeed.initialize(
            model=model, optimizer=optimizer, lr_scheduler=scheduler, config=deepspeed_config(cfg), dist_init_required=False
        )
        runner = engine
    elif ranks.across:
        import ray.train.torch

        runner = ray.train.torch.prepare_model(model, parallel_strategy_kwargs={"find_unused_parameters": False})
    else:
        runner = model
    logger = _MlflowLogger(config.get("mlflow")) if lead else None
    deploy = deployment_groups(cfg.memory_dir, starts, val, cfg.model, prior) if lead else []
    keep = _selection(model, processor, cfg, config["base_model"], prior) if lead else None
    if start_epoch == 0:
        untrained = {"train_loss": float("nan"), "lr": 0.0, "items_per_s": 0.0}
        _end_of_epoch(model, processor, (val, deploy), cfg, 0, step, untrained, ranks, logger, None, history, keep)
    trainable = [p for p in model.parameters() if p.requires_grad]
    for epoch in range(start_epoch, cfg.optim.epochs):
        model.train()
        order = np.random.default_rng([cfg.optim.seed, epoch]).permutation(len(train))
        batches = {
            r: _rank_batches(train, order, r, world, per_rank, steps_per_epoch, cfg.optim.tasks_per_batch) for r in ranks.mine
        }
        n_pairs = ranks.global_sum([sum(len(g.pairs) for batch in batches[r] for g in batch) for r in ranks.mine])
        scale = steps_per_epoch * world / n_pairs  # the epoch optimises the mean over all its pairs (losses.py)
        pair_loss_sum, items, t0 = dict.fromkeys(ranks.mine, 0.0), 0, time.monotonic()
        for b in range(steps_per_epoch):
            grads = None
            for r in ranks.mine:
                with ranks.on(r):
                    loss_sum, n = batch_loss(runner, processor, batches[r][b], cfg, reduction="sum")
                pair_loss_sum[r] += float(loss_sum.detach())
                loss = loss_sum * scale
                _check_finite(loss, ranks, epoch, b)
                if engine is not None:
                    engine.backward(loss)
                    engine.step()
                else:
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if not ranks.across and world > 1:  # DDP's all-reduce, in this process: sum of grad * (1 / world)
                        scaled = [p.grad * (1.0 / world) for p in trainable]
                        grads = scaled if grads is None else [g + x for g, x in zip(grads, scaled)]
                items += n
            if engine is None:
                if grads is not None:
                    for p, g in zip(trainable, grads):
                        p.grad = g
                torch.nn.utils.clip_grad_norm_(trainable, cfg.optim.max_grad_norm)
                optimizer.step()
                scheduler.step()
            step += 1
        train_metrics = {
            "train_loss": ranks.global_sum(list(pair_loss_sum.values())) / n_pairs,  # mean over every pair of the epoch
            "lr": float(scheduler.get_last_lr()[0]),
            "items_per_s": items * (world // len(ranks.mine)) / max(time.monotonic() - t0, 1e-9),
            "train_seconds": time.monotonic() - t0,  # this epoch's training steps on this process
        }
        state = (optimizer, scheduler, engine, config, resumes, prior)
        _end_of_epoch(model, processor, (val, deploy), cfg, epoch + 1, step, train_metrics, ranks, logger, state, history, keep)


def _check_finite(loss: torch.Tensor, ranks: Ranks, epoch: int, step: int) -> None:
    if ranks.any_true(not bool(torch.isfinite(loss.detach()).all())):
        raise NonFiniteLoss(
            f"non-finite loss at epoch {epoch + 1}, step {step}: training stopped, the last reported checkpoint is kept"
        )


def _rank_batches(train: list[Group], order, rank: int, world: int, per_rank: int, steps: int, size: int) -> list[list[Group]]:
    """``rank``'s shard of this epoch's order, in ``steps`` batches of ``size`` tasks (a short shard
    padded from its start, so that every rank takes the same number of steps)."""
    mine = [train[order[(rank + world * i) % len(train)]] for i in range(per_rank)]
    return [mine[b * size : (b + 1) * size] or mine[:size] for b in range(steps)]


def best_epoch(history: list[dict], metric: str) -> int | None:
    """The epoch with the highest ``metric`` (NaN never wins; a tie keeps the earlier epoch)."""
    scored = [(e[metric], -int(e["epoch"])) for e in history if not math.isnan(e.get(metric, math.nan))]
    return -max(scored)[1] if scored else None


def _selection(model: BTScorer, processor, cfg: TrainRetrieverConfig, base_model: str, prior):
    """With ``optim.select``: a callback that saves the scorer into ``<output_dir>/selected_scorer``
    (atomically: a temp folder, then a rename) whenever the epoch just validated is the best so far."""
    metric = cfg.optim.select
    if metric == "last":
        return None
    out = Path(cfg.output_dir)

    def keep(history: list[dict]) -> None:
        epoch = int(history[-1]["epoch"])
        if best_epoch(history, metric) != epoch:
            return
        tmp = out / (SELECTED_DIR + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        save_scorer(model, processor, tmp, base_model, cfg.model, prior)
        (tmp / SELECTED_FILE).write_text(json.dumps({"epoch": epoch, "metric": metric, "value": history[-1][metric]}))
        shutil.rmtree(out / SELECTED_DIR, ignore_errors=True)
        tmp.rename(out / SELECTED_DIR)

    return keep


def _end_of_epoch(
    model, processor, val_sets, cfg, epoch, step, train_metrics, ranks: Ranks, logger, state, history: list[dict], keep=None
) -> None:
    """Rank 0 validates, logs, and (``keep``: ``optim.select``) saves a new best scorer before the
    checkpoint is reported, so a resumed run never misses an epoch's selection."""
    lead = 0 in ranks.mine
    metrics = {"epoch": epoch, "step": step, **train_metrics}
    if model.prior_weight is not None:  # how much of stage 1's logit the score keeps
        metrics["prior_weight"] = float(model.prior_weight.detach())
    if lead:
        val, deploy = val_sets
        metrics.update(evaluate(score_groups(model, processor, val, cfg.model.max_length), val, cfg.optim.decisive_margin))
        if deploy:
            metrics.update(deployment_metrics(score_groups(model, processor, deploy, cfg.model.max_length), deploy))
        if logger:
            logger.log(metrics, epoch)
        history.append({k: float(v) for k, v in metrics.items()})
        if keep is not None:
            keep(history)
    if state is None:
        ranks.session.report(metrics)
        return
    optimizer, scheduler, engine, config, resumes, prior = state
    rng = ranks.rng_states()
    with tempfile.TemporaryDirectory() as d:
        if lead:
            torch.save(
                {
                    "epoch": epoch,
                    "step": step,
                    "trainable": _trainable(model),
                    "optimizer": optimizer.state_dict() if engine is None else None,
                    "scheduler": scheduler.state_dict() if engine is None else None,
                    "rng": rng,  # every rank's torch RNG (LoRA dropout), by rank
                },
                Path(d) / STATE_FILE,
            )
            save_scorer(model, processor, Path(d) / "scorer", config["base_model"], cfg.model, prior)
            (Path(d) / HISTORY_FILE).write_text(json.dumps(history))
            (Path(d) / RESUMES_FILE).write_text(json.dumps(resumes))
            ranks.session.report(metrics, checkpoint=ranks.session.Checkpoint.from_directory(d))
        else:
            ranks.session.report(metrics)


def _restore(model, optimizer, scheduler, cfg, ranks: Ranks) -> tuple[int, int, list[dict], list[int]]:
    """Resume from the session's latest checkpoint, if this run has one: (epoch, step, history, the
    epochs resumed from). Each rank's RNG starts from here (the state now, or the checkpoint's).
    (With DeepSpeed only the weights come back; optimizer moments restart.)"""
    ranks.start_rng()
    ckpt = ranks.session.get_checkpoint()
    if ckpt is None:
        return 0, 0, [], []
    with ckpt.as_directory() as d:
        state = torch.load(Path(d) / STATE_FILE, weights_only=False)
        history = read_history(Path(d))
        resumes = read_resumes(Path(d)) + [int(state["epoch"])]
    rng = state.get("rng") or []
    # each rank's dropout masks go on as if never stopped (a rank new to the run keeps its own)
    ranks.rng.update({r: rng[r] for r in ranks.mine if r < len(rng)})
    params = dict(model.named_parameters())
    with torch.no_grad():
        for name, value in state["trainable"].items():
            params[name].copy_(value)
    if state["optimizer"] is not None and cfg.distributed.strategy == "ddp":
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
    return int(state["epoch"]), int(state["step"]), history, resumes


def read_history(checkpoint_dir: Path) -> list[dict]:
    path = Path(checkpoint_dir) / HISTORY_FILE
    return json.loads(path.read_text()) if path.exists() else []


def read_resumes(checkpoint_dir: Path) -> list[int]:
    path = Path(checkpoint_dir) / RESUMES_FILE
    return json.loads(path.read_text()) if path.exists() else []


class _MlflowLogger:
    """Rank-0 metric logging into the run the driver created."""

    def __init__(self, spec: dict | None):
        self.client = None
        if spec:
            from mlflow import MlflowClient

            self.client, self.run_id = MlflowClient(tracking_uri=spec["uri"]), spec["run_id"]

    def log(self, metrics: dict[str, float], step: int) -> None:
        if self.client is None:
            return
        from ..tracking import log_once

        log_once(self.client, self.run_id, metrics, step)  # an epoch redone after a restart is logged once
