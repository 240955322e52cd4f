"""What each lever of MART's re-ranker does, and the interaction scaling curve, on a finished pipeline run.

    python bench/reranker_levers.py --run runs/pipeline [--variants pre0 pre200 pre400 last ...]
    python bench/reranker_levers.py --run runs/pipeline --report     # table and plots of what ran

Every variant trains the re-ranker again with one setting changed (its pretraining, then the
fine-tuning on the run's own collection) into ``<run>/levers/<variant>/`` and re-runs the evaluate
stage there, with the run's probe episodes copied in (PA, o_1 and the Oracle are the run's own).
Methods: PA, Scene encoder, Scene encoder + RAP, MART, Oracle; both memory protocols.

    run          the run's own evaluation (the reference row: no training, no rollouts)
    preN         pretraining on the first N generated tasks of the run's interaction (pre0: none)
    last         the run's own training, its last epoch's scorer (checkpoint selection off)
    images       pre0 with the tiny LLaVA's random ViT on the prompts' images (the run: text only)
    eye          pre0 seeing the prompts' images through stage 1 (model.eye: scene_encoder)
    compact      pre0 with the compact template (two spellings: ``red ball`` / ``red_ball_1``)
    noprior      pre0 without the stage-1 prior (the scorer alone re-ranks stage 1's top-k)
    noselect     pre0, its last epoch's scorer

The scaling curve is MART - Scene encoder (novel_task, paired task bootstrap) against the
interaction episodes the scorer was trained on: the run's collection plus, per ``preN``, the
generated tasks' episodes. ``--report`` writes ``<run>/levers/levers.md``, ``scaling.png`` and
logs both to an MLflow run ``reranker-levers`` in the run's store.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

METHODS = ["PA", "Scene encoder", "Scene encoder + RAP", "MART", "Oracle"]
FIXED = ("run", "last", "images", "eye", "compact", "noprior", "noselect")


def stage_config(run: Path, stage: str, cls):
    return cls.model_validate(json.loads((run / "stages" / f"{stage}.json").read_text())["config"])


def _update(config, **fields):
    """A pydantic config with nested fields changed (``optim={"select": "last"}``)."""
    data = config.model_dump()
    for k, v in fields.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    return type(config).model_validate(data)


def train_variant(run: Path, name: str) -> Path:
    """The variant's scorer folder (trained here unless the variant reuses the run's training)."""
    from mart_dist.config import PretrainConfig, TrainRetrieverConfig
    from mart_dist.jobs.pretrain import pretrain_retriever, pretrained_scorer
    from mart_dist.jobs.train import train_retriever

    train = stage_config(run, "train", TrainRetrieverConfig)
    if name == "last":
        return last_checkpoint_scorer(Path(train.output_dir))
    out = run / "levers" / name
    match = re.fullmatch(r"pre(\d+)", name)
    size = int(match.group(1)) if match else 0
    model = {"init_from": None}
    if size:
        pre = stage_config(run, "pretrain", PretrainConfig)
        pre = _update(pre, output_dir=out, optim={"max_train_tasks": size}, mlflow={"enabled": False})
        if not (pretrained_scorer(out) / "scorer.json").exists():
            pretrain_retriever(pre)
        model["init_from"] = pretrained_scorer(out)
    if name in ("images", "eye"):
        model.update(use_images=True, max_milestone_images=2, eye="scene_encoder" if name == "eye" else "vision_tower")
    if name == "compact":
        model["template"] = "compact"
    if name == "noprior":
        model["stage1_prior"] = False
    optim = {"select": "last"} if name == "noselect" else {}
    cfg = _update(train, output_dir=out / "retriever", model=model, optim=optim, mlflow={"enabled": False})
    if not (Path(cfg.output_dir) / "scorer" / "scorer.json").exists():
        train_retriever(cfg)
    return Path(cfg.output_dir) / "scorer"


def last_checkpoint_scorer(train_dir: Path) -> Path:
    """The scorer of a training's last epoch (its newest Ray Train checkpoint)."""
    from mart_dist.train.loop import read_history

    found = sorted(
        (train_dir / "ray_train" / "train").glob("checkpoint_*/scorer"), key=lambda p: read_history(p.parent)[-1]["epoch"]
    )
    if not found:
        raise FileNotFoundError(f"{train_dir / 'ray_train'}: no checkpoint with a scorer")
    return found[-1]


def evaluate_variant(run: Path, name: str, scorer: Path) -> dict:
    from mart_dist.config import EvaluateConfig
    from mart_dist.jobs.evaluate import evaluate

    base = stage_config(run, "evaluate", EvaluateConfig)
    if name == "run":
        return json.loads((Path(base.output_dir) / "results.json").read_text())
    out = run / "levers" / name / "evaluation"
    if not (out / "results.json").exists():
        if not (out / "probe").exists():
            shutil.copytree(Path(base.output_dir) / "probe", out / "probe")
        evaluate(_update(base, output_dir=out, scorer_dir=scorer, methods=METHODS, mlflow={"enabled": False}))
    return json.loads((out / "results.json").read_text())


def interaction_episodes(run: Path, name: str) -> int:
    """Episodes the variant's scorer learned from: the run's collection, plus its pretraining's
    (its train tasks times the interaction collection's episodes per task)."""
    from mart_dist import schemas
    from mart_dist.config import PretrainConfig
    from mart_dist.jobs.pretrain import interaction_data

    own = schemas.read_table("episodes", run / "collect" / "episodes").num_rows
    match = re.fullmatch(r"pre(\d+)", name)
    if name in ("run", "last"):
        pre_dir = run / "pretrain_retriever"
    elif match and int(match.group(1)):
        pre_dir = run / "levers" / name / "pretrain_retriever"
    else:
        return own
    if not (pre_dir / "summary.json").exists():
        return own
    tasks = json.loads((pre_dir / "summary.json").read_text())["train_tasks"]
    folder = interaction_data(stage_config(run, "pretrain", PretrainConfig))  # cached: nothing runs
    ids = schemas.read_table("episodes", folder / "collect" / "episodes").column("task_id")
    return own + round(tasks * len(ids) / len(set(ids.to_pylist())))


def row(run: Path, name: str, results: dict) -> dict:
    out = {"variant": name, "episodes": interaction_episodes(run, name)}
    for protocol in ("with_own", "novel_task"):
        r = results[protocol]
        for m in METHODS:
            if m in r:
                out[f"{protocol}.{m}"] = r[m]["sr"]
        for other in ("Scene encoder", "Scene encoder + RAP", "RAP", "PA"):
            d = results["differences"][protocol].get(f"MART-{other}")
            if d:
                out[f"{protocol}.MART-{other}"] = (d["diff"], d["lo"], d["hi"])
        out[f"{protocol}.top1_same_home"] = results["retrieval"][protocol]["MART"]["top1_same_scene"]
    return out


def format_table(rows: list[dict]) -> str:
    lines = [
        "| variant | interaction episodes | novel_task SR: Scene encoder / SE + RAP / MART | MART - Scene encoder [95%] "
        "| MART - SE + RAP [95%] | MART top-1 same home | with_own SR: SE / MART | with_own MART - SE [95%] |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def diff(r, key):
        d = r.get(key)
        return f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]" if d else "-"

    def sr(r, key):
        return f"{r[key]:.3f}" if key in r else "-"

    for r in rows:
        n = "novel_task"
        lines.append(
            f"| {r['variant']} | {r['episodes']:,} | {sr(r, n + '.Scene encoder')} / {sr(r, n + '.Scene encoder + RAP')} / "
            f"{sr(r, n + '.MART')} | {diff(r, n + '.MART-Scene encoder')} | {diff(r, n + '.MART-Scene encoder + RAP')} | "
            f"{r[n + '.top1_same_home']:.3f} | {sr(r, 'with_own.Scene encoder')} / {sr(r, 'with_own.MART')} | "
            f"{diff(r, 'with_own.MART-Scene encoder')} |"
        )
    return "\n".join(lines)


def plot_scaling(rows: list[dict], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = sorted((r for r in rows if r["variant"].startswith("pre") or r["variant"] == "run"), key=lambda r: r["episodes"])
    curve = [r for r in curve if "novel_task.MART-Scene encoder" in r]
    if not curve:
        return None
    x = [r["episodes"] for r in curve]
    d = [r["novel_task.MART-Scene encoder"] for r in curve]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.errorbar(x, [v[0] for v in d], yerr=[[v[0] - v[1] for v in d], [v[2] - v[0] for v in d]], marker="o", capsize=4)
    for xi, r in zip(x, curve):
        y = r["novel_task.MART-Scene encoder"][0]
        ax.annotate(r["variant"], (xi, y), fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.axhline(0, color="grey", lw=1)
    ax.axhline(0.03, color="tab:green", ls="--", lw=1, label="target +0.03")
    ax.set_xscale("symlog", linthresh=1000)
    ax.set_xlabel("interaction episodes the scorer was trained on")
    ax.set_ylabel("SR(MART) - SR(Scene encoder), novel_task")
    ax.set_title("MART's re-ranker against stage 1 alone (paired 95% interval)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def report(run: Path, rows: list[dict]) -> None:
    from mlflow import MlflowClient

    from mart_dist.config import MlflowConfig
    from mart_dist.tracking import create_run

    folder = run / "levers"
    folder.mkdir(parents=True, exist_ok=True)
    table = format_table(rows)
    (folder / "levers.md").write_text(table + "\n")
    (folder / "levers.json").write_text(json.dumps(rows, indent=2))
    png = plot_scaling(rows, folder / "scaling.png")
    print(table)
    ref = create_run(MlflowConfig(), run, {"variants": ",".join(r["variant"] for r in rows)}, "reranker-levers")
    if ref:
        client = MlflowClient(ref.uri)
        for path in (folder / "levers.md", png):
            if path:
                client.log_artifact(ref.run_id, str(path))
        client.set_terminated(ref.run_id)


def main() -> None:
    from inputs import a_pipeline

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=Path("runs/pipeline"))
    p.add_argument("--variants", nargs="*", default=["run", "pre0", "last"])
    p.add_argument("--report", action="store_true", help="only tabulate and plot the variants that finished")
    args = p.parse_args()
    a_pipeline(args.run, "stages/evaluate.json")
    bad = [v for v in args.variants if v not in FIXED and not re.fullmatch(r"pre\d+", v)]
    if bad:
        p.error(f"unknown variants {bad}: choose from {', '.join(FIXED)} or preN")
    rows = []
    for name in args.variants:
        if args.report and name != "run" and not (args.run / "levers" / name / "evaluation" / "results.json").exists():
            continue  # --report: only what finished
        scorer = Path() if name == "run" or args.report else train_variant(args.run, name)
        rows.append(row(args.run, name, evaluate_variant(args.run, name, scorer)))
        print(format_table(rows[-1:]), flush=True)
    report(args.run, rows)


if __name__ == "__main__":
    main()
