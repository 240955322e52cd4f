"""Job ``sweep-retriever``: several trainings from one base config, summarised in one table.

Each experiment is the base ``train-retriever`` config with nested overrides, trained into
``<output_dir>/<name>`` and tracked as its own MLflow run; the table (``sweep.md``, printed)
lists configuration, data size, steps, minutes and the final validation metrics.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..config import SweepConfig, TrainRetrieverConfig, load_config


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_sweep(cfg: SweepConfig) -> list[dict[str, Any]]:
    from .train import train_retriever

    base = load_config(cfg.base, TrainRetrieverConfig).model_dump(mode="json")
    rows = []
    for exp in cfg.experiments:
        raw = _merge(base, exp.overrides)
        raw["output_dir"] = str(Path(cfg.output_dir) / exp.name)
        raw["mlflow"] = {**raw.get("mlflow", {}), "run_name": exp.name}
        tcfg = TrainRetrieverConfig.model_validate(raw)
        start = time.monotonic()
        summary = train_retriever(tcfg)
        final = summary["final"]
        rows.append(
            {
                "name": exp.name,
                "overrides": json.dumps(exp.overrides, separators=(",", ":")),
                "train_tasks": summary["train_tasks"],
                "val_tasks": summary["val_tasks"],
                "epochs": final.get("epoch"),
                "steps": final.get("step"),
                "minutes": (time.monotonic() - start) / 60,
                "decisive_acc": final.get("val_decisive_acc"),
                "pair_acc": final.get("val_pair_acc"),
                "top1_regret": final.get("val_top1_regret"),
                "trap_acc": final.get("val_trap_acc", float("nan")),
                "text_sim_regret": summary["text_similarity"].get("val_top1_regret", float("nan")),
                "text_sim_trap_acc": summary["text_similarity"].get("val_trap_acc", float("nan")),
            }
        )
        (Path(cfg.output_dir) / "sweep.md").write_text(format_table(rows))
    return rows


def _f(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def format_table(rows: list[dict[str, Any]]) -> str:
    """One row per experiment; the text-similarity columns are measured on that experiment's own
    validation split (experiments over different data have different validation tasks)."""
    head = (
        "| experiment | overrides | train/val tasks | epochs | steps | min | decisive acc | pair acc | top-1 regret | "
        "trap acc | text-sim regret | text-sim trap acc |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r['name']} | `{r['overrides']}` | {r['train_tasks']}/{r['val_tasks']} | {r['epochs']} | {r['steps']} | "
            f"{r['minutes']:.1f} | {_f(r['decisive_acc'])} | {_f(r['pair_acc'])} | {_f(r['top1_regret'])} | "
            f"{_f(r['trap_acc'])} | {_f(r['text_sim_regret'])} | {_f(r['text_sim_trap_acc'])} |"
        )
    return "\n".join(lines) + "\n"
