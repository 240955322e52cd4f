"""What each lever of two-stage retrieval does, measured by rollouts on a finished pipeline run.

    python bench/stage1_ablation.py --run runs/pipeline [--variants pretrained untrained first ...]

Every variant re-runs the evaluate stage of ``--run`` with one setting changed, into
``<run>/ablations/<variant>/`` (the run's probe episodes are copied in and reused, so PA and o_1
are the same for every variant), with the methods PA, Scene encoder and MART:

    pretrained   the run's own settings (the reference row)
    untrained    stage 1 with a randomly initialised encoder (pretraining off)
    first        stage 1 sees only a reference's first image (what RAP compares)
    milestones2  ... its first image and 2 milestone images (what MART's prompt holds)
    milestones   ... its first image and every milestone
    k4, k16      MART re-ranks stage 1's top 4 / top 16 (the run's default: rerank_k)

It prints SR of Scene encoder and MART and stage 1's top-1 same-home rate and recall@8 per
protocol, and writes ``<run>/ablations/ablation.md`` and ``ablation.png``. The one-stage MART and
abstention on/off are methods of the main table (MART one-stage, MART+Abstain).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

VARIANTS = ("pretrained", "untrained", "first", "milestones2", "milestones", "k4", "k16")


def variant_config(base, name: str, run: Path):
    out = run / "ablations" / name
    update = {"output_dir": out / "evaluation", "methods": ["PA", "Scene encoder", "MART"], "mlflow": {"enabled": False}}
    if name == "untrained":
        update["scene_encoder"] = untrained_encoder(Path(base.scene_encoder), out / "untrained_encoder")
    elif name in ("first", "milestones2", "milestones"):
        update["stage1_images"] = name
    elif name.startswith("k"):
        update["rerank_k"] = int(name[1:])
    return type(base).model_validate({**base.model_dump(), **update})


def untrained_encoder(trained: Path, target: Path) -> Path:
    """The trained encoder's architecture and config with its initial (random) weights."""
    import torch

    from mart_dist.retrieval.stage1.encoder import META_FILE, EncoderShape, ViewEncoder, save_encoder

    meta = json.loads((trained / META_FILE).read_text())
    torch.manual_seed(meta["config"]["seed"])
    shape = EncoderShape(**{**meta["shape"], "channels": tuple(meta["shape"]["channels"])})
    save_encoder(ViewEncoder(shape), target, {**meta["config"], "steps": 0}, [])
    return target


def run_variant(cfg, probe: Path) -> dict:
    from mart_dist.jobs.evaluate import evaluate

    out = Path(cfg.output_dir)
    if not (out / "probe").exists():
        shutil.copytree(probe, out / "probe")
    evaluate(cfg)
    return json.loads((out / "results.json").read_text())


def memory_table(run: Path, encoder: Path) -> str:
    """Stage 1 against RAP's ranking and the untrained encoder on the run's train (validation)
    and test memories, no rollouts: each trajectory's start panorama is the query, every other
    trajectory a candidate (novel_task)."""
    from mart_dist import schemas
    from mart_dist.images import decode_png
    from mart_dist.records import Task, Trajectory
    from mart_dist.retrieval.quality import same_scene_quality
    from mart_dist.retrieval.retrievers import Query, SimilarityRetriever
    from mart_dist.retrieval.stage1.encoder import load_stage1
    from mart_dist.train.scene_encoder import memory_quality

    lines = ["| memory | ranker | top-1 same home | recall@8 |", "|---|---|---|---|"]
    untrained = untrained_encoder(encoder, run / "ablations" / "untrained" / "untrained_encoder")
    for split in ("train", "test"):
        memory = schemas.read_records("memory", run / "memory" / f"{split}.parquet", Trajectory)
        tasks = {t.task_id: t for t in schemas.read_records("tasks", run / "tasks" / f"{split}.parquet", Task)}
        rap, rankings = SimilarityRetriever(), {}
        for traj in memory:
            query = Query(tasks[traj.task_id], traj.steps[0].feedback, decode_png(traj.steps[0].image))
            ranking = rap.rank(query, [t for t in memory if t is not traj])
            rankings[(traj.task_id, 0)] = ranking
        scenes = ({t: tasks[t].scene_id for t in tasks}, {t.traj_id: t.scene_id for t in memory})
        rows = {
            "RAP (text + colour histogram)": same_scene_quality(rankings, *scenes),
            "scene encoder, untrained": memory_quality(load_stage1(untrained), memory),
            "scene encoder, pretrained": memory_quality(load_stage1(encoder), memory),
        }
        for name, q in rows.items():
            lines.append(f"| {split} | {name} | {q['top1_same_scene']:.3f} | {q['recall_at_8']:.3f} |")
    return "\n".join(lines)


def main() -> None:
    from inputs import a_pipeline

    from mart_dist.config import EvaluateConfig

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=Path("runs/pipeline"))
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS)
    args = p.parse_args()
    a_pipeline(args.run, "stages/evaluate.json")
    base = EvaluateConfig.model_validate(json.loads((args.run / "stages" / "evaluate.json").read_text())["config"])
    (args.run / "ablations").mkdir(parents=True, exist_ok=True)
    quality = memory_table(args.run, Path(base.scene_encoder))
    print(quality, flush=True)
    (args.run / "ablations" / "stage1_memories.md").write_text(quality + "\n")
    rows = []
    for name in args.variants:
        results = run_variant(variant_config(base, name, args.run), Path(base.output_dir) / "probe")
        for protocol in base.protocols:
            r, q = results[protocol], results["retrieval"][protocol]["Scene encoder"]
            rows.append(
                {
                    "variant": name,
                    "protocol": protocol,
                    "PA": r["PA"]["sr"],
                    "Scene encoder": r["Scene encoder"]["sr"],
                    "MART": r["MART"]["sr"],
                    "top1_same_scene": q["top1_same_scene"],
                    "recall_at_8": q["recall_at_8"],
                }
            )
        print(format_table(rows), flush=True)
    if rows:
        (args.run / "ablations" / "ablation.md").write_text(format_table(rows) + "\n")
        plot(rows, args.run / "ablations" / "ablation.png")


def format_table(rows: list[dict]) -> str:
    head = "| variant | protocol | SR PA | SR Scene encoder | SR MART | stage 1 top-1 same home | stage 1 recall@8 |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['protocol']} | {r['PA']:.3f} | {r['Scene encoder']:.3f} | {r['MART']:.3f} | "
            f"{r['top1_same_scene']:.3f} | {r['recall_at_8']:.3f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    protocols = sorted({r["protocol"] for r in rows})
    fig, axes = plt.subplots(1, len(protocols), figsize=(7 * len(protocols), 3.8), squeeze=False)
    for ax, protocol in zip(axes[0], protocols):
        sel = [r for r in rows if r["protocol"] == protocol]
        x = np.arange(len(sel))
        for i, key in enumerate(("Scene encoder", "MART", "top1_same_scene")):
            ax.bar(
                x + (i - 1) * 0.27, [r[key] for r in sel], 0.27, label="stage 1 top-1 same home" if "top1" in key else f"SR {key}"
            )
        ax.axhline(sel[0]["PA"], color="grey", ls="--", lw=1, label="SR PA")
        ax.set_xticks(x, [r["variant"] for r in sel], fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_title(f"stage 1 levers: {protocol}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
