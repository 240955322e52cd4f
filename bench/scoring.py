"""Retrieval scoring speed: the engine (batched, shared-prefix KV cache, cached vision features)
vs naive per-candidate scoring (the training path, one prompt at a time), same prompts, one run.

Each query scores the whole memory (M candidates). The engine starts cold (no image features)
so its time includes embedding every memory image once; a second, warm pass shows the
steady state of an evaluation that queries the same memory many times. Goal: ratio >= 2x.

Usage: python bench/scoring.py [--memory runs/local] [--scorer runs/local/retriever/scorer] [--queries 4]
       (without a trained scorer a tiny untrained one is built: speed does not depend on weights)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from mart_dist import schemas
from mart_dist.config import ScorerModelConfig
from mart_dist.images import decode_png
from mart_dist.records import Task, Trajectory
from mart_dist.retrieval.local_model import build_local_model
from mart_dist.retrieval.retrievers import MartRetriever, Query
from mart_dist.retrieval.scorer import build_scorer, save_scorer
from mart_dist.retrieval.scoring import naive_scores


def _scorer(path: str | None, memory: list[Trajectory], tmp: Path) -> Path:
    if path and (Path(path) / "scorer.json").exists():
        return Path(path)
    cfg = ScorerModelConfig()
    texts = [s.feedback for t in memory for s in t.steps] + [t.instruction for t in memory] + ["task now ref score m do"]
    base = build_local_model(tmp / "base", texts, cfg.local)
    scorer, processor = build_scorer(str(base), cfg)
    return save_scorer(scorer, processor, tmp / "scorer", str(base), cfg)


def main() -> None:
    from inputs import MEMORY, SCORER, require

    ap = argparse.ArgumentParser()
    ap.add_argument("--memory", default="runs/local")
    ap.add_argument("--scorer", default="runs/local/retriever/scorer")
    ap.add_argument("--queries", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    require(
        (
            Path(args.memory) / "memory" / "test.parquet",
            MEMORY,
        ),
        (Path(args.scorer), SCORER),
    )
    memory = schemas.read_records("memory", Path(args.memory) / "memory" / "test.parquet", Trajectory)
    tasks = {t.task_id: t for t in schemas.read_records("tasks", Path(args.memory) / "tasks" / "test.parquet", Task)}
    with tempfile.TemporaryDirectory() as tmp:
        mart = MartRetriever(_scorer(args.scorer, memory, Path(tmp)), batch_size=args.batch_size)
        queries = []
        for traj in memory[: args.queries]:  # o_1 stand-in: the first observation of the task's own trajectory
            first = traj.steps[0]
            queries.append(Query(tasks[traj.task_id], first.feedback, decode_png(first.image) if first.image else None))
        prompts = [mart.prompts(q, memory) for q in queries]
        engine = mart.engine
        n = sum(len(p) for p in prompts)
        t0 = time.perf_counter()
        naive = [naive_scores(engine.backbone, engine.head, engine.processor, p, engine.max_length) for p in prompts]
        t_naive = time.perf_counter() - t0
        t0 = time.perf_counter()
        cold = [engine.scores(p) for p in prompts]
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = [engine.scores(p) for p in prompts]
        t_warm = time.perf_counter() - t0
    diff = max(float(np.abs(a - b).max()) for a, b in zip(naive, cold + warm))
    images = sum(len(p.images) for ps in prompts for p in ps)
    print(
        f"{len(queries)} queries x {len(memory)} candidates = {n} prompts, {images} images in them; "
        f"images on the model: {mart.cfg.use_images}"
    )
    print(f"naive per-candidate     {t_naive:7.2f} s   {n / t_naive:7.1f} candidates/s")
    print(f"engine, cold            {t_cold:7.2f} s   {n / t_cold:7.1f} candidates/s   ratio {t_naive / t_cold:5.2f}x")
    print(f"engine, warm            {t_warm:7.2f} s   {n / t_warm:7.1f} candidates/s   ratio {t_naive / t_warm:5.2f}x")
    print(f"images embedded once    {engine.stats['images_embedded']}; max |score diff| vs naive {diff:.2e}")


if __name__ == "__main__":
    main()
