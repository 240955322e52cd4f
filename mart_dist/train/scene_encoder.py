"""Pretraining of the scene encoder on a stream of generated homes (see retrieval/stage1/encoder.py).

A step draws ``batch_scenes`` homes from a sliding window of the most recent chunks of the
stream. For each home one trajectory is the query (its start panorama, as o_1 is) and another
trajectory of the same home is the positive (preferably one that saw the query's target). Every
other reference in the batch is a negative; ``hard_negatives`` more are added: from other homes
with the same instruction where the window holds them or, with ``mined_negatives``, ANCE-style
from the encoder's own ranking (:func:`mine_negatives`: every ``mine_every`` steps each sample of
the window is scored, as a query, against every other home's references by the current encoder;
a batch's query brings one of the other-home references it ranks highest; ``mine_bank_chunks``
widens the references mined from to the homes of that many recent chunks, beyond the window).
Loss: InfoNCE over the batch (:func:`~mart_dist.retrieval.stage1.encoder.info_nce`).

``positives: room`` picks a positive that shows o_1's room where the home has one; ``home`` picks
any sibling of the home, as the test memory offers them (about one query in five has no sibling
that entered its start room).

Chunks keep arriving during training (one every ``steps_per_chunk`` steps; the window drops the
oldest), so the encoder sees far more homes than it could memorise, and the schedule does not
depend on how fast the planner runs: a config always trains the same encoder.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch

from ..abstraction import mentions
from ..records import Trajectory
from ..retrieval.stage1.encoder import (
    SceneEmbedder,
    ViewEncoder,
    image_indices,
    info_nce,
    late_interaction,
    pad_sets,
    split_views,
    step_room,
    trajectory_views,
)


@dataclass
class Sample:
    scene_id: str
    instruction: str
    targets: list[str]
    query: np.ndarray  # the start panorama's views (what o_1 shows)
    views: np.ndarray  # the views stage 1 sees of this trajectory as a reference
    feedback: str  # all its steps' feedback (did it see a target?)
    start_room: tuple = ()  # generator facts, for choosing positives only: the room o_1 shows
    rooms: frozenset = frozenset()  # the rooms of the images stage 1 sees of it


def samples(trajs: list[Trajectory], targets: dict[str, list[str]], images: str, view_px: int) -> list[Sample]:
    from ..images import decode_png

    return [
        Sample(
            t.scene_id,
            t.instruction,
            targets[t.task_id],
            np.stack(split_views(decode_png(t.steps[0].image), view_px)),
            trajectory_views(t, images, view_px),
            "\n".join(s.feedback for s in t.steps),
            step_room(t, 0),
            frozenset(step_room(t, i) for i in image_indices(t, images)),
        )
        for t in trajs
    ]


class Window:
    """The most recent ``size`` chunks of the stream, grouped by home; ``bank``: the most recent
    chunks kept for mining negatives (at least the window's)."""

    def __init__(self, size: int, bank: int = 0):
        self.chunks: deque[list[Sample]] = deque(maxlen=size)
        self.bank: deque[list[Sample]] = deque(maxlen=max(size, bank))
        self.homes_seen = 0

    def add(self, chunk: list[Sample]) -> None:
        self.chunks.append(chunk)
        self.bank.append(chunk)
        self.homes_seen += len({s.scene_id for s in chunk})

    def samples(self) -> list[Sample]:
        return [s for chunk in self.chunks for s in chunk]

    def bank_samples(self) -> list[Sample]:
        return [s for chunk in self.bank for s in chunk]

    def batch(
        self,
        rng: np.random.Generator,
        n: int,
        hard: int,
        views: int = 0,
        positives: str = "room",
        mined: dict[int, list[Sample]] | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Query view sets and reference view sets (positives first, then hard negatives); with
        ``views`` each reference keeps a random subset of that many views (all: 0). ``mined``: a
        sample's hard negatives by :func:`mine_negatives` (its id -> samples of other homes)."""
        by_scene: dict[str, list[Sample]] = {}
        for chunk in self.chunks:
            for s in chunk:
                by_scene.setdefault(s.scene_id, []).append(s)
        scenes = sorted(k for k, v in by_scene.items() if len(v) >= 2)
        picked = [scenes[i] for i in rng.choice(len(scenes), size=min(n, len(scenes)), replace=False)]
        queries, refs, hard_refs = [], [], []
        by_instruction: dict[str, list[Sample]] = {}
        for group in by_scene.values():
            for s in group:
                by_instruction.setdefault(s.instruction, []).append(s)
        for scene in picked:
            group = by_scene[scene]
            q = group[int(rng.integers(len(group)))]
            pos = _positive(q, [s for s in group if s is not q], rng, positives)
            queries.append(q.query)
            refs.append(pos.views)
            if mined is not None and id(q) in mined:
                traps = [s for s in mined[id(q)] if s.scene_id not in picked]
            else:
                traps = [s for s in by_instruction[q.instruction] if s.scene_id not in picked]
            if traps and len(hard_refs) < hard:
                hard_refs.append(traps[int(rng.integers(len(traps)))].views)
        return queries, [_subset(r, views, rng) for r in refs + hard_refs]


def _subset(views: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if not n or len(views) <= n:
        return views
    return views[np.sort(rng.choice(len(views), size=n, replace=False))]


def _positive(q: Sample, others: list[Sample], rng: np.random.Generator, mode: str = "room") -> Sample:
    """``room``: a same-home reference that shows o_1's room and saw a target of the query, else
    the best of those two it can have (a sibling that never entered the start room shares little
    visible with o_1). ``home``: any same-home reference."""
    seen = lambda s: any(mentions(s.feedback, t) for t in q.targets)  # noqa: E731
    rules = (lambda s: True,) if mode == "home" else ()
    rules = rules or (lambda s: q.start_room in s.rooms and seen(s), lambda s: q.start_room in s.rooms, seen, lambda s: True)
    for keep in rules:
        pool = [s for s in others if keep(s)]
        if pool:
            return pool[int(rng.integers(len(pool)))]
    raise ValueError("a home with one trajectory has no positive")


def embed_sets(model: ViewEncoder, sets: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    flat = torch.from_numpy(np.concatenate(sets))
    return pad_sets(list(model(flat).split([len(s) * model.per_view for s in sets])))


@torch.no_grad()
def mine_negatives(
    model: ViewEncoder,
    pool: list[Sample],
    keep: int,
    views: int,
    rng: np.random.Generator,
    bank: list[Sample] | None = None,
) -> dict[int, list[Sample]]:
    """ANCE-style hard negatives: each sample of ``pool`` as a query (its start panorama) against
    every reference of another home in ``bank`` (default: the pool; ``views`` random views each,
    as in training) by the current encoder; its ``keep`` best-scored other-home samples, by the
    sample's id."""
    bank = pool if bank is None else bank
    was_training = model.training
    embedder = SceneEmbedder(model)  # eval mode, no gradients, in batches
    q, qmask = pad_sets(embedder.embed_sets([s.query for s in pool]))
    r, rmask = pad_sets(embedder.embed_sets([_subset(s.views, views, rng) for s in bank]))
    scene = np.array([s.scene_id for s in pool])
    ref_scene = np.array([s.scene_id for s in bank])
    out: dict[int, list[Sample]] = {}
    block = _query_block(q, r)
    for a0 in range(0, len(pool), block):
        scores = late_interaction(q[a0 : a0 + block], qmask[a0 : a0 + block], r, rmask)
        scores.masked_fill_(torch.from_numpy(scene[a0 : a0 + block, None] == ref_scene[None, :]), -float("inf"))
        top = scores.topk(min(keep, len(bank)), dim=1).indices.tolist()
        out.update((id(pool[a0 + a]), [bank[j] for j in row if ref_scene[j] != scene[a0 + a]]) for a, row in enumerate(top))
    model.train(was_training)
    return out


def _query_block(q: torch.Tensor, r: torch.Tensor) -> int:
    """Queries scored at a time against all of ``r``: about 200 MB of view-to-view similarities."""
    return max(1, int(5e7 // (r.shape[0] * r.shape[1] * q.shape[1])))


def memory_quality(embedder: SceneEmbedder, memory: list[Trajectory], k: int = 8, distractors: list[Trajectory] = ()) -> dict:
    """Top-1 same-scene and recall@k over ``memory``: each trajectory's start panorama is the
    query, every other trajectory a candidate (the novel_task protocol); ``distractors`` are
    candidates too (other homes), never queries. A query whose home has no other trajectory is
    skipped (:func:`~mart_dist.retrieval.quality.same_scene_quality`'s rule)."""
    candidates = [*memory, *distractors]
    r, rmask = pad_sets(embedder.memory(candidates))
    q, qmask = pad_sets([embedder.query(_first_image(t)) for t in memory])
    scene = np.array([t.scene_id for t in candidates])
    top1, recall = [], []
    block = _query_block(q, r)
    for a0 in range(0, len(memory), block):
        scores = late_interaction(q[a0 : a0 + block], qmask[a0 : a0 + block], r, rmask)
        scores[torch.arange(len(scores)), torch.arange(a0, a0 + len(scores))] = -float("inf")  # its own
        top = scores.topk(min(k, len(candidates) - 1), dim=1).indices.numpy()
        for a, row in enumerate(top):
            own = scene[a0 + a]
            if (scene[: len(memory)] == own).sum() > 1:
                top1.append(scene[row[0]] == own)
                recall.append((scene[row] == own).any())
    mean = lambda x: float(np.mean(x)) if x else float("nan")  # noqa: E731
    return {"top1_same_scene": mean(top1), f"recall_at_{k}": mean(recall), "n_queries": len(top1)}


def _first_image(t: Trajectory) -> np.ndarray:
    from ..images import decode_png

    return decode_png(t.steps[0].image)


@dataclass
class TrainSettings:
    steps: int
    batch_scenes: int
    hard_negatives: int
    lr: float
    tau: float
    eval_every: int
    seed: int
    train_views: int = 0  # views per reference in a batch (a random subset; 0: all)
    steps_per_chunk: int = 15  # a new chunk enters the window every this many steps
    min_chunks: int = 2  # chunks in the window before the first step
    positives: str = "room"  # room | home (see the module's docstring)
    mined_negatives: int = 0  # other-home references kept per sample by mine_negatives (0: instruction traps)
    mine_every: int = 50  # steps between two minings
    mine_bank_chunks: int = 0  # chunks whose homes are mined from (0: the window's)


def train_scene_encoder(
    model: ViewEncoder,
    stream: Iterator[list[Sample]],
    window: Window,
    settings: TrainSettings,
    evaluate: Callable[[int], dict[str, float]],
    log: Callable[[int, dict[str, float]], None],
    progress=None,
) -> list[dict]:
    """``stream`` yields the chunks in order; one enters the window every ``steps_per_chunk``
    steps, whatever the machine's speed, so a config trains the same encoder everywhere.
    ``evaluate(step)`` returns the curves' points; ``log`` records them."""
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, settings.lr, total_steps=settings.steps, pct_start=0.05)
    for _ in range(settings.min_chunks):
        window.add(next(stream))
    history, losses, t0, mined = [], [], time.monotonic(), None
    for step in range(1, settings.steps + 1):
        if step % settings.steps_per_chunk == 0:
            window.add(next(stream))
        if settings.mined_negatives and (step - 1) % settings.mine_every == 0:
            bank = window.bank_samples() if settings.mine_bank_chunks else None
            mined = mine_negatives(model, window.samples(), settings.mined_negatives, settings.train_views, rng, bank)
        model.train()
        queries, refs = window.batch(
            rng, settings.batch_scenes, settings.hard_negatives, settings.train_views, settings.positives, mined
        )
        q, qmask = embed_sets(model, queries)
        r, rmask = embed_sets(model, refs)
        loss = info_nce(late_interaction(q, qmask, r, rmask), settings.tau)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if progress is not None:
            progress.update(1)
            progress.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", homes=window.homes_seen, refresh=False)
        if step % settings.eval_every == 0 or step == settings.steps:
            model.eval()
            point = {
                "step": step,
                "loss": float(np.mean(losses[-settings.eval_every :])),
                "homes_seen": window.homes_seen,
                "seconds": time.monotonic() - t0,
                **evaluate(step),
            }
            history.append(point)
            log(step, point)
    return history
