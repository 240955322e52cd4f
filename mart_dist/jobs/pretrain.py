"""Job ``pretrain-retriever``: pretraining of the local scorer on generated scenes.

The local scorer is a tiny LLaVA built from scratch: nothing pretrained is there for LoRA or BT
fine-tuning to adapt (the paper adapts LLaVA, pretrained on web data). The benchmark's generator
supplies what a few thousand noisy SR pairs cannot: unlimited scenes and expert trajectories with
dense labels. This job

1. builds an expert memory of ``benchmark`` (another seed: scenes disjoint from the benchmark's
   train, validation and test scenes) in ``<output_dir>/pretrain_memory``;
2. trains the whole scorer (Ray Train, the same loop, loss and input as fine-tuning) on
   retrieval-shaped candidate sets labelled by the generator: a candidate is useful when it comes
   from the task's scene and saw one of the task's targets (``retrieval.data.generated_groups``),
   in ``<output_dir>/pretrain_retriever``.

BT fine-tuning then starts from ``pretrain_retriever/scorer`` (``model.init_from``). The
generator's facts supervise this stage only; the scorer's input stays what retrieval sees.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..config import BuildMemoryConfig, PretrainConfig, TrainRetrieverConfig

MEMORY, RETRIEVER = "pretrain_memory", "pretrain_retriever"


def pretrained_scorer(output_dir: Path) -> Path:
    return Path(output_dir) / RETRIEVER / "scorer"


def pretrain_retriever(cfg: PretrainConfig) -> dict:
    from .build_memory import build_memory
    from .train import train_retriever

    out = Path(cfg.output_dir)
    memory = out / MEMORY
    manifest = memory / "manifest.json"
    if not manifest.exists() or json.loads(manifest.read_text())["benchmark"] != cfg.benchmark.model_dump(mode="json"):
        build_memory(BuildMemoryConfig(output_dir=memory, benchmark=cfg.benchmark, planner=cfg.planner, ray=cfg.ray))
    mlflow = cfg.mlflow.model_copy(update={"run_name": cfg.mlflow.run_name or "pretrain-retriever"})
    return train_retriever(
        TrainRetrieverConfig(
            memory_dir=memory,
            collect_dir=memory,
            output_dir=out / RETRIEVER,
            model=cfg.model,
            optim=cfg.optim,
            distributed=cfg.distributed,
            ray=cfg.ray,
            mlflow=mlflow,
            data="generated",
            generated_references=cfg.references_per_task,
        )
    )
