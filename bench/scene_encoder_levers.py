"""What each lever of the scene encoder's pretraining buys in home identity. By hand:

    python bench/scene_encoder_levers.py --runs runs/pipeline runs/pipeline_seed1 [--variants base steps900 ...]
    python bench/scene_encoder_levers.py --runs runs/pipeline runs/pipeline_seed1 --report

Every variant is ``jobs/pretrain_scene_encoder.yaml`` with one change (``VARIANTS``), trained by
the job itself into ``runs/scene_encoders/<config hash>/`` (a variant already there, or shipped,
trains nothing and keeps the time it took). Each is measured without rollouts on the test memory
of every ``--runs`` pipeline run (benchmark seeds 0 and 1 in the default runs): each trajectory's
start panorama is the query, every other trajectory of the memory a candidate (novel_task), and
again with ``--distractors`` trajectories of the job's distractor homes among the candidates.
Each row also splits top-1 by whether the query's home holds a sibling trajectory that entered
the query's start room (the generator's room facts, for this table only): what o_1 shows of a
home, that sibling can match by pixels; the other queries hold the headroom.
Rows go to ``runs/scene_encoder_levers/levers.json`` as they are measured; ``--report`` writes
``levers.md`` and ``curves.png`` (the held-out curves of every variant).

    python bench/scene_encoder_levers.py --runs runs/pipeline runs/pipeline_seed1 --rollouts VARIANT

re-runs each run's evaluation with that variant's encoder as stage 1 (PA and Scene encoder, the
run's probe copied in: the same tasks, o_1 and start seeds) into ``<run>/stage1_levers/VARIANT/``
and prints SR(Scene encoder) with the paired difference against the run's own stage 1, per
protocol (``rollouts.json``). MART is not in it: its scorer was trained on the run's stage 1.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

OUT = Path("runs/scene_encoder_levers")
BASE = Path("jobs/pretrain_scene_encoder.yaml")
VARIANTS: dict[str, list[str]] = {
    "base": [],
    "steps600": ["steps=600"],
    "steps1200": ["steps=1200"],
    "mined": ["mined_negatives=16"],
    "home_positives": ["positives=home"],
    "wide": ["channels=[64, 128, 256]"],
    "dim128": ["dim=128"],
    "batch96": ["batch_scenes=96"],
    "views32": ["train_views=32"],
    "regions2": ["regions=2"],
    "regions3": ["regions=3"],
}


def variant_config(name: str, extra: list[str]):
    from mart_dist.config import SceneEncoderConfig, load_config

    over = ["export_dir=null", "mlflow.enabled=false", *VARIANTS.get(name, []), *extra]
    return load_config(BASE, SceneEncoderConfig, over)


def measure(name: str, extra: list[str], runs: list[Path], distractors: int) -> dict:
    from mart_dist import schemas
    from mart_dist.jobs.scene_encoder import distractor_memory, encoder_dir, pretrain_scene_encoder
    from mart_dist.records import Trajectory
    from mart_dist.retrieval.stage1.encoder import META_FILE, load_stage1
    from mart_dist.train.scene_encoder import memory_quality

    cfg = variant_config(name, extra)
    t0 = time.monotonic()
    path = pretrain_scene_encoder(cfg)
    meta = json.loads((encoder_dir(cfg) / META_FILE).read_text())
    row = {"variant": name, "encoder": path.name, "changes": VARIANTS.get(name, []) + extra}
    row["pretraining_s"] = meta["history"][-1]["seconds"]  # the training's own clock, cached or not
    row["this_call_s"] = time.monotonic() - t0
    embedder = load_stage1(path)
    others = distractor_memory(cfg, distractors)
    for run in runs:
        memory = schemas.read_records("memory", run / "memory" / "test.parquet", Trajectory)
        for label, extra_refs in ((run.name, []), (f"{run.name}+{distractors}", others)):
            q = memory_quality(embedder, memory, distractors=extra_refs)
            row[f"{label}.top1"], row[f"{label}.recall8"] = q["top1_same_scene"], q["recall_at_8"]
        row[f"{run.name}.by_start_room"] = top1_by_start_room(embedder, memory)
    row["heldout_curve"] = [(h["step"], h["heldout.top1_same_scene"]) for h in meta["history"]]
    return row


def top1_by_start_room(embedder, memory) -> dict:
    """Top-1 same home split by whether a sibling of the query entered its start room (step meta)."""
    import torch

    from mart_dist.images import decode_png
    from mart_dist.retrieval.quality import sibling_entered
    from mart_dist.retrieval.stage1.encoder import late_interaction, pad_sets

    r, rmask = pad_sets(embedder.memory(memory))
    q, qmask = pad_sets([embedder.query(decode_png(t.steps[0].image)) for t in memory])
    scores = torch.cat([late_interaction(q[a : a + 16], qmask[a : a + 16], r, rmask) for a in range(0, len(memory), 16)])
    scores.fill_diagonal_(-float("inf"))
    out: dict = {"entered": [], "not_entered": []}
    for qt, top in zip(memory, scores.argmax(1).tolist()):
        out["entered" if sibling_entered(qt, memory) else "not_entered"].append(memory[top].scene_id == qt.scene_id)
    return {k: {"share": len(v) / len(memory), "top1": sum(v) / max(1, len(v))} for k, v in out.items()}


def _split(encoder: Path, run: Path) -> dict:
    from mart_dist import schemas
    from mart_dist.records import Trajectory
    from mart_dist.retrieval.stage1.encoder import load_stage1

    return top1_by_start_room(load_stage1(encoder), schemas.read_records("memory", run / "memory" / "test.parquet", Trajectory))


def report(rows: list[dict], runs: list[Path], distractors: int) -> str:
    cols = [(f"{r.name}{s}.{m}", f"{r.name}{s} {m}") for r in runs for s in ("", f"+{distractors}") for m in ("top1", "recall8")]
    lines = [
        "| variant | change | " + " | ".join(c[1] for c in cols) + " | pretraining s |",
        "|---|---|" + "---|" * (len(cols) + 1),
    ]
    for r in rows:
        cells = " | ".join(f"{r[k]:.3f}" if k in r else "-" for k, _ in cols)
        lines.append(f"| {r['variant']} | {', '.join(r['changes']) or '(shipped config)'} | {cells} | {r['pretraining_s']:.0f} |")
    lines += ["", "Top-1 same home by whether a sibling entered the query's start room (share of queries: top-1):", ""]
    lines += ["| variant | " + " | ".join(f"{r.name}: entered | {r.name}: not entered" for r in runs) + " |"]
    lines += ["|---|" + "---|---|" * len(runs)]
    for r in rows:
        cells = []
        for run in runs:
            split = r.get(f"{run.name}.by_start_room", {})
            cells += [
                f"{split[k]['share']:.3f}: {split[k]['top1']:.3f}" if k in split else "-" for k in ("entered", "not_entered")
            ]
        lines.append(f"| {r['variant']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in rows:
        steps, top1 = zip(*r["heldout_curve"])
        ax.plot(steps, top1, marker="o", label=r["variant"])
    ax.set_xlabel("pretraining step")
    ax.set_ylabel("held-out generated homes: top-1 same home")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def sr_by_task(evaluation: Path, protocol: str, method: str) -> dict[str, float]:
    """Task -> SR of ``method``'s top-1 in a finished evaluation (its retrievals and episodes)."""
    import pyarrow.parquet as pq

    from mart_dist import schemas

    filters = [("protocol", "=", protocol), ("method", "=", method), ("rank", "=", 0)]
    top1 = pq.read_table(evaluation / "retrievals.parquet", filters=filters).to_pylist()
    outcome = {}
    for part in ("probe", "rollouts"):
        for e in schemas.read_table("episodes", evaluation / part / "episodes").to_pylist():
            if e["status"] != "infra_error":
                outcome[(e["task_id"], e["reference_id"], e["repeat"])] = float(e["success"])
    by_task: dict[str, list[float]] = {}
    for r in top1:
        key = (r["task_id"], r["reference_id"], r["repeat"])
        if key in outcome:
            by_task.setdefault(r["task_id"], []).append(outcome[key])
    return {t: sum(v) / len(v) for t, v in by_task.items()}


def rollouts(variant: str, extra: list[str], runs: list[Path]) -> list[dict]:
    from mart_dist.config import EvaluateConfig
    from mart_dist.jobs.evaluate import evaluate
    from mart_dist.jobs.scene_encoder import encoder_dir
    from mart_dist.metrics import paired_difference

    encoder = encoder_dir(variant_config(variant, extra))
    rows = []
    for run in runs:
        base = EvaluateConfig.model_validate(json.loads((run / "stages" / "evaluate.json").read_text())["config"])
        out = run / "stage1_levers" / variant / "evaluation"
        if not (out / "results.json").exists():
            if not (out / "probe").exists():
                shutil.copytree(Path(base.output_dir) / "probe", out / "probe")
            update = {"output_dir": out, "scene_encoder": encoder, "memory_index": None, "methods": ["PA", "Scene encoder"]}
            evaluate(type(base).model_validate({**base.model_dump(), **update, "mlflow": {"enabled": False}}))
        for protocol in base.protocols:
            new, old = sr_by_task(out, protocol, "Scene encoder"), sr_by_task(Path(base.output_dir), protocol, "Scene encoder")
            common = sorted(set(new) & set(old))
            diff = paired_difference([new[t] for t in common], [old[t] for t in common])
            row = {"run": run.name, "protocol": protocol, "variant": variant, "tasks": len(common)}
            row |= {"new": sum(new[t] for t in common) / len(common), "old": sum(old[t] for t in common) / len(common)}
            rows.append(row | {"diff": diff})
            print(
                f"{run.name} {protocol}: Scene encoder {row['old']:.3f} -> {row['new']:.3f}, "
                f"{diff[0]:+.3f} [{diff[1]:+.3f}, {diff[2]:+.3f}] over {len(common)} tasks",
                flush=True,
            )
    (OUT / "rollouts.json").write_text(json.dumps(rows, indent=2))
    return rows


def main() -> None:
    from inputs import a_pipeline

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", type=Path, default=[Path("runs/pipeline")])
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--set", nargs="*", default=[], help="overrides applied to every variant (key=value)")
    p.add_argument("--distractors", type=int, default=2000)
    p.add_argument("--report", action="store_true")
    p.add_argument("--rollouts", metavar="VARIANT", help="evaluate stage 1 with this variant's encoder (rollouts)")
    args = p.parse_args()
    for run in args.runs:
        a_pipeline(run, "memory/test.parquet")
    OUT.mkdir(parents=True, exist_ok=True)
    if args.rollouts:
        rollouts(args.rollouts, args.set, args.runs)
        return
    store = OUT / "levers.json"
    rows = json.loads(store.read_text()) if store.exists() else []
    if not args.report:
        for name in args.variants:
            row = measure(name, args.set, args.runs, args.distractors)
            rows = [r for r in rows if r["variant"] != name] + [row]
            store.write_text(json.dumps(rows, indent=2))
            print(report([row], args.runs, args.distractors), flush=True)
    for row in rows:  # rows measured before the split existed
        for run in args.runs:
            if f"{run.name}.by_start_room" not in row:
                row[f"{run.name}.by_start_room"] = _split(Path("runs/scene_encoders") / row["encoder"], run)
    store.write_text(json.dumps(rows, indent=2))
    table = report(rows, args.runs, args.distractors)
    (OUT / "levers.md").write_text(table + "\n")
    plot(rows, OUT / "curves.png")
    print(table)


if __name__ == "__main__":
    main()
