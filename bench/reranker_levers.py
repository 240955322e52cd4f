"""What each lever of MART's re-ranker does, and the interaction scaling curve, on a finished pipeline run.

    python bench/reranker_levers.py --run runs/pipeline [--variants pre0 pre200 pre400 last ...]
    python bench/reranker_levers.py --run runs/pipeline --report     # table and plots of what ran

Every variant trains the re-ranker again with one setting changed (its pretraining, then the
fine-tuning on the run's own collection) into ``<run>/levers/<variant>/`` and re-runs the evaluate
stage there, with the run's probe episodes copied in (PA, o_1 and the Oracle are the run's own).
Methods: PA, RAP, Scene encoder, Scene encoder + RAP, MART, Oracle; both memory protocols.

    run          the run's own evaluation (the reference row: no training, no rollouts)
    preN         pretraining on the first N generated tasks of the run's interaction (pre0: none)
    last         the run's own training, its last epoch's scorer (checkpoint selection off)
    images       pre0 with the tiny LLaVA's random ViT on the prompts' images (the run: text only)
    eye          pre0 seeing the prompts' images through stage 1 (model.eye: scene_encoder)
    compact      pre0 with the compact template (two spellings: ``red ball`` / ``red_ball_1``)
    noprior      pre0 without the stage-1 prior (the scorer alone re-ranks stage 1's top-k)
    noselect     pre0, its last epoch's scorer
    lr1e-3       the run's fine-tuning at learning rate 1e-3 (the head's reach: 10x the run's)
    errsN        the run's fine-tuning on a collection whose candidates stage 1 drew from the train
                 memory plus N thousand distractor trajectories (``--distractors``, the 100,000-task
                 build: its trajectories after the first 20,000, which the +20,000 test memory
                 holds): wrong homes that look right, rolled out with the run's plan and budget
    rerankK      the run's scorer re-ranking stage 1's top K (evaluate.rerank_k; no training)
    A+B          a training variant A evaluated with rerankK B (``errs20+rerank16``)

``--memory D`` evaluates each variant on ``D`` as well (a test memory with distractors and its
index, built by ``bench/stage1_scale.py``: ``OUT/d20000``): Scene encoder and MART, the probe the
two-reference one of ``bench/memory_scale.py``. Each row gives the pairs' split of the collection
the variant was fine-tuned on: the own trajectory, a sibling (another task of the home), another
benchmark home, a distractor home.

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

METHODS = ["PA", "RAP", "Scene encoder", "Scene encoder + RAP", "MART", "Oracle"]
FIXED = ("run", "last", "images", "eye", "compact", "noprior", "noselect", "lr1e-3")
PATTERNS = (r"pre\d+", r"errs\d+", r"rerank\d+")
TEST_DISTRACTORS = 20_000  # the distractors bench/stage1_scale.py puts in the +20,000 test memory
LARGE_METHODS = ["Scene encoder", "MART"]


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
    if name == "run" or re.fullmatch(r"rerank\d+", name):
        return Path(train.output_dir) / "scorer"
    out = run / "levers" / name
    if name == "lr1e-3" or name.startswith("errs"):
        fields = {"optim": {"lr": 1e-3}} if name == "lr1e-3" else distracted_collection(run, name)
        cfg = _update(train, output_dir=out / "retriever", mlflow={"enabled": False}, **fields)
        if not (Path(cfg.output_dir) / "scorer" / "scorer.json").exists():
            train_retriever(cfg)
        return Path(cfg.output_dir) / "scorer"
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


DISTRACTORS = Path("runs/memory_100k")  # --distractors


def distracted_collection(run: Path, name: str) -> dict:
    """The run's collection again, with its plan and budget, its candidates drawn by stage 1 from
    the train memory plus N thousand distractors (``<run>/levers/errsN/memory``, indexed as
    evaluate's memory is): the train config's fields that point at it."""

    from stage1_scale import _distractor_rows, distracted_memory  # the bench beside this one

    from mart_dist.config import CollectConfig
    from mart_dist.jobs.collect import collect_preferences

    base = stage_config(run, "collect", CollectConfig)
    root = run / "levers" / name / "memory"
    if not (root / "index" / "train" / "index.json").exists():
        rows = _distractor_rows(DISTRACTORS, TEST_DISTRACTORS + int(name[4:]) * 1000)[TEST_DISTRACTORS:]
        distracted_memory(run, "train", DISTRACTORS, rows, base.scene_encoder, root)
    collect = run / "levers" / name / "collect"
    if not (collect / "pairs.parquet").exists():
        fields = {"memory_dir": root, "output_dir": collect, "memory_index": root / "index" / "train"}
        collect_preferences(_update(base, mlflow={"enabled": False}, **fields))
    return {"memory_dir": root, "collect_dir": collect}


def pair_split(run: Path, name: str) -> dict[str, int]:
    """How the pairs of the variant's fine-tuning collection split, winner > loser, by what each
    reference is to the task: its own trajectory, a sibling (another task of its home), another
    benchmark home, a distractor (a trajectory the run's memory does not hold)."""
    import collections

    import pyarrow.parquet as pq

    folder = run / "levers" / name if name.startswith("errs") else run
    table = pq.read_table(folder / "memory" / "train.parquet", columns=["traj_id", "scene_id", "task_id"])
    scene = dict(zip(table.column("traj_id").to_pylist(), table.column("scene_id").to_pylist()))
    task = dict(zip(table.column("traj_id").to_pylist(), table.column("task_id").to_pylist()))
    home = dict(zip(table.column("task_id").to_pylist(), table.column("scene_id").to_pylist()))
    ours = set(pq.read_table(run / "memory" / "train.parquet", columns=["traj_id"]).column("traj_id").to_pylist())

    def kind(t: str, ref: str) -> str:
        if ref not in ours:
            return "distractor"
        return "own" if task[ref] == t else "sibling" if scene[ref] == home[t] else "other"

    pairs = pq.read_table(folder / "collect" / "pairs.parquet", columns=["task_id", "chosen_id", "rejected_id"])
    rows = zip(*(pairs.column(c).to_pylist() for c in ("task_id", "chosen_id", "rejected_id")))
    return dict(collections.Counter(f"{kind(t, w)}>{kind(t, lo)}" for t, w, lo in rows).most_common())


def last_checkpoint_scorer(train_dir: Path) -> Path:
    """The scorer of a training's last epoch (its newest Ray Train checkpoint)."""
    from mart_dist.train.loop import read_history

    found = sorted(
        (train_dir / "ray_train" / "train").glob("checkpoint_*/scorer"), key=lambda p: read_history(p.parent)[-1]["epoch"]
    )
    if not found:
        raise FileNotFoundError(f"{train_dir / 'ray_train'}: no checkpoint with a scorer")
    return found[-1]


def evaluate_variant(run: Path, name: str, scorer: Path, memory: Path | None = None) -> dict:
    """The variant's evaluation on the run's memory, or on ``memory`` (a test memory with
    distractors: Scene encoder and MART; the run's own row there is stage1_scale's evaluation)."""
    import yaml

    from mart_dist.config import EvaluateConfig
    from mart_dist.jobs.evaluate import evaluate

    base = stage_config(run, "evaluate", EvaluateConfig)
    depth = re.search(r"rerank(\d+)", name)
    fields = {"rerank_k": int(depth.group(1))} if depth else {}
    if memory is None:
        if name == "run":
            return json.loads((Path(base.output_dir) / "results.json").read_text())
        probe, out, methods = Path(base.output_dir) / "probe", run / "levers" / name / "evaluation", METHODS
    else:
        from memory_scale import _evaluate_config  # the bench beside this one: one way to write it

        if name == "run":
            return json.loads((memory / "evaluation_shortlist256" / "results.json").read_text())
        base = EvaluateConfig.model_validate(yaml.safe_load(_evaluate_config(run, memory, LARGE_METHODS).read_text()))
        probe, methods = memory / "evaluation_shortlist256" / "probe", LARGE_METHODS
        out = run / "levers" / name / f"evaluation_{memory.name}"
    if not (out / "results.json").exists():
        if probe.exists() and not (out / "probe").exists():
            shutil.copytree(probe, out / "probe")
        evaluate(_update(base, output_dir=out, scorer_dir=scorer, methods=methods, mlflow={"enabled": False}, **fields))
    return json.loads((out / "results.json").read_text())


def interaction_episodes(run: Path, name: str) -> int:
    """Episodes the variant's scorer learned from: the run's collection, plus its pretraining's
    (its train tasks times the interaction collection's episodes per task)."""
    from mart_dist import cache, schemas
    from mart_dist.config import CollectConfig, PretrainConfig
    from mart_dist.jobs.pretrain import interaction_entry

    name = name.split("+")[0]
    collect = run / "levers" / name / "collect" if name.startswith("errs") else run / "collect"
    own = schemas.read_table("episodes", collect / "episodes").num_rows
    match = re.fullmatch(r"pre(\d+)", name)
    if name in ("run", "last", "lr1e-3") or name.startswith(("errs", "rerank")):  # fine-tuned from the run's pretraining
        pre_dir = run / "pretrain_retriever"
    elif match and int(match.group(1)):
        pre_dir = run / "levers" / name / "pretrain_retriever"
    else:
        return own
    if not (pre_dir / "summary.json").exists():
        return own
    tasks = json.loads((pre_dir / "summary.json").read_text())["train_tasks"]
    entry = interaction_entry(stage_config(run, "pretrain", PretrainConfig))
    if cache.published(entry):
        ids = schemas.read_table("episodes", entry.path / "collect" / "episodes").column("task_id").to_pylist()
        return own + round(tasks * len(ids) / len(set(ids)))
    plan = stage_config(run, "collect", CollectConfig).plan  # a shipped scorer: its collection's plan, no reference too
    return own + tasks * (plan.references_per_task + 1) * plan.repeats


def row(run: Path, name: str, results: dict, large: dict | None = None) -> dict:
    """``large``: the variant's evaluation on the memory with distractors."""
    out = {"variant": name, "episodes": interaction_episodes(run, name), "pairs": pair_split(run, name.split("+")[0])}
    for tag, res in (("", results), ("large.", large)):
        for protocol in ("with_own", "novel_task") if res else ():
            r = res[protocol]
            for m in METHODS:
                if m in r:
                    out[f"{tag}{protocol}.{m}"] = r[m]["sr"]
            for other in ("Scene encoder", "Scene encoder + RAP", "RAP", "PA"):
                d = res["differences"][protocol].get(f"MART-{other}")
                if d:
                    out[f"{tag}{protocol}.MART-{other}"] = (d["diff"], d["lo"], d["hi"])
            for m in ("Scene encoder", "MART"):
                out[f"{tag}{protocol}.{m}.top1_same_home"] = res["retrieval"][protocol][m]["top1_same_scene"]
    return out


def format_table(rows: list[dict]) -> str:
    large = any("large.novel_task.MART" in r for r in rows)
    lines = [
        "| variant | interaction episodes | novel_task SR: SE / SE + RAP / MART | MART - SE [95%] | MART top-1 same home "
        "| with_own SR: RAP / SE + RAP / MART | with_own MART - RAP [95%] |"
        + (" +distractors novel_task SR: SE / MART | MART - SE [95%] | top-1 same home: SE / MART |" if large else ""),
        "|---|---|---|---|---|---|---|" + ("---|---|---|" if large else ""),
    ]

    def diff(r, key):
        d = r.get(key)
        return f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]" if d else "-"

    def num(r, *keys):
        return " / ".join(f"{r[k]:.3f}" if k in r else "-" for k in keys)

    for r in rows:
        n, w, g = "novel_task.", "with_own.", "large.novel_task."
        lines.append(
            f"| {r['variant']} | {r['episodes']:,} | {num(r, n + 'Scene encoder', n + 'Scene encoder + RAP', n + 'MART')} "
            f"| {diff(r, n + 'MART-Scene encoder')} | {num(r, n + 'MART.top1_same_home')} "
            f"| {num(r, w + 'RAP', w + 'Scene encoder + RAP', w + 'MART')} | {diff(r, w + 'MART-RAP')} |"
            + (
                f" {num(r, g + 'Scene encoder', g + 'MART')} | {diff(r, g + 'MART-Scene encoder')} "
                f"| {num(r, g + 'Scene encoder.top1_same_home', g + 'MART.top1_same_home')} |"
                if large
                else ""
            )
        )
    lines += ["", "Pairs (winner > loser) of each variant's fine-tuning collection:", ""]
    lines += [f"- {r['variant']}: " + ", ".join(f"{k} {v:,}" for k, v in r["pairs"].items()) for r in rows]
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


def _known(part: str) -> bool:
    return part in FIXED or any(re.fullmatch(x, part) for x in PATTERNS)


def main() -> None:
    global DISTRACTORS
    from inputs import a_pipeline, require

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=Path("runs/pipeline"))
    p.add_argument("--variants", nargs="*", default=["run", "pre0", "last"])
    p.add_argument("--memory", type=Path, default=None, help="a test memory with distractors (stage1_scale's OUT/d20000)")
    p.add_argument("--distractors", type=Path, default=DISTRACTORS, help="errsN: the 100,000-task build-memory output")
    p.add_argument("--report", action="store_true", help="only tabulate and plot the variants that finished")
    args = p.parse_args()
    a_pipeline(args.run, "stages/evaluate.json")
    DISTRACTORS = args.distractors
    bad = [v for v in args.variants if not all(_known(part) for part in v.split("+"))]
    if bad:
        p.error(f"unknown variants {bad}: choose from {', '.join(FIXED)}, preN, errsN, rerankK, or A+rerankK")
    if args.memory:
        require((args.memory / "index" / "test", "python bench/stage1_scale.py RUN DISTRACTORS OUT --sr RUN (OUT/d20000)"))
    if any(v.startswith("errs") for v in args.variants):
        require((args.distractors / "memory" / "train.parquet", "mart build-memory --config jobs/build_memory_100k.yaml"))
    rows = []
    for name in args.variants:
        out = args.run / "levers" / name
        if args.report and name != "run" and not (out / "evaluation" / "results.json").exists():
            continue  # --report: only what finished
        scorer = Path() if args.report else train_variant(args.run, name.split("+")[0])
        large = evaluate_variant(args.run, name, scorer, args.memory) if args.memory else None
        rows.append(row(args.run, name, evaluate_variant(args.run, name, scorer), large))
        print(format_table(rows[-1:]), flush=True)
    report(args.run, rows)


if __name__ == "__main__":
    main()
