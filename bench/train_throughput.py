"""Scorer training throughput: listwise over unique items vs pairwise, same data and model, one run.

Per epoch, pairwise runs 2 sequences per pair and listwise one per unique (task, reference):
with all C(K,2) pairs present the ideal speed-up is K-1 (goal >= 0.8 x (K-1)); with ties
dropped it is 2P/K for P pairs per task. Both variants are measured: the collected pairs, and
the same prompts with every pair of distinct references ("all pairs").

Usage: python bench/train_throughput.py [--memory runs/local] [--collect runs/local/collect] [--tasks 24]
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from mart_dist.config import TrainRetrieverConfig
from mart_dist.retrieval.data import load_groups
from mart_dist.retrieval.local_model import build_local_model
from mart_dist.retrieval.scorer import build_scorer
from mart_dist.train.loop import batch_loss


def epoch_seconds(cfg, base, groups) -> float:
    torch.manual_seed(0)
    model, proc = build_scorer(base, cfg.model)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    start = time.perf_counter()
    for i in range(0, len(groups), cfg.optim.tasks_per_batch):
        loss, _ = batch_loss(model, proc, groups[i : i + cfg.optim.tasks_per_batch], cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return time.perf_counter() - start


def main() -> None:
    from inputs import COLLECTION, MEMORY, require

    ap = argparse.ArgumentParser()
    ap.add_argument("--memory", default="runs/local")
    ap.add_argument("--collect", default="runs/local/collect")
    ap.add_argument("--tasks", type=int, default=24)
    args = ap.parse_args()
    require(
        (
            Path(args.memory) / "memory" / "train.parquet",
            MEMORY,
        ),
        (
            Path(args.collect) / "pairs.parquet",
            COLLECTION,
        ),
    )
    torch.set_num_threads(1)
    base_cfg = TrainRetrieverConfig.model_validate(
        {"memory_dir": args.memory, "collect_dir": args.collect, "output_dir": "unused", "model": {"lora": {"dropout": 0.0}}}
    )
    train, _, _ = load_groups(base_cfg.memory_dir, base_cfg.collect_dir, base_cfg.model, 0, 0.2, args.tasks)
    with tempfile.TemporaryDirectory() as d:
        base = str(build_local_model(d, [p.text for g in train for p in g.prompts], base_cfg.model.local))
        k = sum(len(g.prompts) for g in train) / len(train)
        variants = {
            "collected pairs": train,
            "all pairs": [
                replace(
                    g,
                    pairs=[
                        (w, lo) if g.srs[w] >= g.srs[lo] else (lo, w)
                        for w, lo in itertools.combinations(range(len(g.prompts)), 2)
                    ],
                )
                for g in train
            ],
        }
        print(f"{len(train)} tasks, K = {k:.1f} references per task, 1 thread")
        for name, groups in variants.items():
            pairs = sum(len(g.pairs) for g in groups) / len(groups)
            t = {}
            for form in ("pairwise", "listwise"):
                cfg = base_cfg.model_copy(update={"optim": base_cfg.optim.model_copy(update={"loss": form})})
                t[form] = epoch_seconds(cfg, base, groups)
            ratio, ideal = t["pairwise"] / t["listwise"], 2 * pairs / k
            print(
                f"{name:>16}: {pairs:.1f} pairs/task; pairwise {t['pairwise']:.2f} s, listwise {t['listwise']:.2f} s per epoch "
                f"-> listwise {ratio:.2f}x faster (ideal 2P/K = {ideal:.2f}x; goal 0.8 x (K-1) = {0.8 * (k - 1):.2f}x)"
            )


if __name__ == "__main__":
    main()
