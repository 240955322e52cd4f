"""The text_fusion re-ranker's levers, measured on held-out generated homes (validation only).

Each variant trains the scorer on one interaction cache (``runs/interaction/<hash>/``: stage 1's
candidates on generated homes, rolled out) with one setting changed from the base below, and is
judged on the same held-out homes by ``val_pick_sr``: the measured SR of its pick among each task's
rolled-out candidates, under both protocols (epoch 0 is stage 1's order). ::

    python bench/fusion_levers.py run runs/interaction/<hash> runs/study/<name> '<json overrides>' [scene_encoder]
    python bench/fusion_levers.py table runs/study/* [--scaling docs/images/fusion_scaling.png --series NAME]
    python bench/fusion_levers.py linear runs/interaction/<hash> [--top 6]

``run`` prints the training's time; ``table`` prints one Markdown row per variant (the epoch the
selection keeps, its val_pick_sr on both protocols, against epoch 0) and plots val_pick_sr against
the number of pretraining tasks for a series: the variant NAME and those named NAME_n<tasks>, which
differ from it only in ``optim.max_train_tasks``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

BASE_MODEL = {
    "backbone": "text_fusion",
    "template": "fusion",
    "use_images": False,
    "lora": {"enabled": False},
    "stage1_prior": True,
    "no_reference_item": False,
}
BASE_OPTIM = {
    "epochs": 6,
    "lr": 1e-3,
    "warmup_ratio": 0.05,
    "scheduler": "cosine",
    "tasks_per_batch": 8,
    "loss": "listwise",
    "val_fraction": 0.25,
    "select": "val_pick_sr",
}


def run(data: Path, out: Path, overrides: dict, scene_encoder: Path) -> None:
    from mart_dist.config import TrainRetrieverConfig
    from mart_dist.jobs.train import train_retriever

    model = {**BASE_MODEL, **overrides.pop("model", {})}
    optim = {**BASE_OPTIM, **overrides.pop("optim", {})}
    cfg = TrainRetrieverConfig.model_validate(
        {
            "memory_dir": str(data),
            "collect_dir": str(data / "collect"),
            "output_dir": str(out),
            "scene_encoder": str(scene_encoder),
            "model": model,
            "optim": optim,
            "distributed": {"num_workers": 2, "strategy": "ddp", "in_process_below": 100_000},
            "mlflow": {"enabled": False},
            "similarity_baseline": False,
            **overrides,
        }
    )
    (out.parent).mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    train_retriever(cfg)
    (out / "variant.json").write_text(json.dumps({"model": model, "optim": optim}, indent=2))
    print(f"{out}: trained in {time.monotonic() - t:.0f} s")


def _row(folder: Path) -> dict | None:
    summary = folder / "summary.json"
    if not summary.exists():
        return None
    s = json.loads(summary.read_text())
    h = {k: dict((int(e), v) for e, v in pts) for k, pts in s["history"].items()}
    kept = int(s["selected"]["epoch"]) if s.get("selected") else max(h["val_pick_sr"])
    return {
        "name": folder.name,
        "train_tasks": s["train_tasks"],
        "val_tasks": s["val_tasks"],
        "kept": kept,
        **{f"{k}@{e}": h[f"val_{k}"][e] for k in ("pick_sr", "with_own_pick_sr", "novel_task_pick_sr") for e in (0, kept)},
        "last": h["val_pick_sr"][max(h["val_pick_sr"])],
    }


def table(folders: list[Path], scaling: Path | None, series: str = "") -> None:
    rows = [r for r in map(_row, folders) if r]
    print("| variant | train / val tasks | kept epoch | val_pick_sr: epoch 0 -> kept (last) | with_own | novel_task |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        k = r["kept"]
        print(
            f"| {r['name']} | {r['train_tasks']} / {r['val_tasks']} | {k} | {r['pick_sr@0']:.3f} -> {r[f'pick_sr@{k}']:.3f} "
            f"({r['last']:.3f}) | {r['with_own_pick_sr@0']:.3f} -> {r[f'with_own_pick_sr@{k}']:.3f} | "
            f"{r['novel_task_pick_sr@0']:.3f} -> {r[f'novel_task_pick_sr@{k}']:.3f} |"
        )
    if scaling is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = sorted((r["train_tasks"], r["name"], r) for r in rows if r["name"] == series or _sized(r["name"], series))
    points = [(n, r) for n, _, r in points]
    if not points:
        raise SystemExit(f"no variant named {series} or {series}_n<tasks>")
    x = [0] + [n for n, _ in points]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for key, label in (("with_own_pick_sr", "with_own"), ("novel_task_pick_sr", "novel_task")):
        first = points[0][1][f"{key}@0"]
        ys = [first] + [r[f"{key}@{r['kept']}"] for _, r in points]
        ax.plot(x, ys, marker="o", label=label)
        print(f"scaling {label}: " + ", ".join(f"{n} tasks {y:.3f}" for n, y in zip(x, ys)))
    ax.set_xlabel("pretraining tasks (generated homes; 0 = stage 1's order)")
    ax.set_ylabel("val_pick_sr (held-out generated homes)")
    ax.set_title("text_fusion re-ranker: selection metric by pretraining data", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(scaling, dpi=110)
    print(f"plot: {scaling}")


FEATURES = ("prior", "task.ref", "task.m max", "task.m mean", "obs.m max", "obs.m mean", "obs.ref")


def linear(data: Path, scene_encoder: Path, top: int | None) -> None:
    """A linear Bradley-Terry model on stage 1's logit and the frozen tower's six cosines (the
    fusion's fixed features), fitted on the train homes' pairs (all, or those among each task's
    ``top`` by stage 1) and judged by the pick's measured SR on the held-out homes."""
    import numpy as np
    import torch

    from mart_dist.config import TrainRetrieverConfig
    from mart_dist.retrieval.data import training_data
    from mart_dist.retrieval.fusion import SHIPPED_TOWER, cosine_features, load_featurizer
    from mart_dist.retrieval.stage1.encoder import stage1_prior
    from mart_dist.train.loop import picked_srs

    cfg = TrainRetrieverConfig.model_validate(
        {
            "memory_dir": str(data),
            "collect_dir": str(data / "collect"),
            "output_dir": "unused",
            "scene_encoder": str(scene_encoder),
            "model": BASE_MODEL,
            "optim": {"val_fraction": BASE_OPTIM["val_fraction"], "pairs_within_stage1_top": top},
            "mlflow": {"enabled": False},
        }
    )
    train, val, _ = training_data(cfg, stage1_prior(cfg))
    featurizer = load_featurizer(SHIPPED_TOWER, cfg.model)

    def features(groups):
        out = []
        for g in groups:
            b = featurizer(g.prompts)
            cos = cosine_features(b["query"], b["candidate"], b["candidate_mask"]).numpy()
            out.append(np.column_stack([np.asarray(g.prior), cos]))
        return out

    xt, xv = features(train), features(val)
    print(f"pairs: {'all' if top is None else f'within the top {top}'}; {len(train)} train / {len(val)} validation tasks")
    for cols in ([0], [0, 1], [0, 2], [0, 1, 2], list(range(7))):
        d = np.array([x[w, cols] - x[lo, cols] for g, x in zip(train, xt) for w, lo in g.pairs])
        full = np.zeros(7)
        full[cols] = _fit_bt(torch.tensor(d))
        picks = picked_srs([x @ full for x in xv], val)
        weights = ", ".join(f"{FEATURES[c]} {full[c]:.2f}" for c in cols)
        own, novel = picks["val_with_own_pick_sr"], picks["val_novel_task_pick_sr"]
        print(f"  {weights}: val pick with_own {own:.3f}, novel_task {novel:.3f}")


def _fit_bt(d, l2: float = 1e-3):
    """The weights minimising mean softplus(-d . w) + l2 |w|^2 (L-BFGS)."""
    import torch

    w = torch.zeros(d.shape[1], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=300)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.softplus(-(d @ w)).mean() + l2 * (w**2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy()


def _sized(name: str, series: str) -> bool:
    return name.startswith(series + "_n") and name[len(series) + 2 :].isdigit()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("data", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("overrides", nargs="?", default="{}")
    r.add_argument("scene_encoder", nargs="?", type=Path)
    t = sub.add_parser("table")
    t.add_argument("folders", nargs="+", type=Path)
    t.add_argument("--scaling", type=Path, help="plot the series' val_pick_sr by pretraining tasks here")
    t.add_argument("--series", default="", help="the scaling series: the variant <series> and <series>_n<tasks>")
    lin = sub.add_parser("linear", help="a linear BT fit on the fusion's fixed features (stage 1 + the tower's cosines)")
    lin.add_argument("data", type=Path)
    lin.add_argument("--top", type=int, help="fit on the pairs among each task's top-k by stage 1 only")
    lin.add_argument("--scene-encoder", type=Path)
    a = p.parse_args()
    from inputs import require

    cache = "mart pretrain-retriever --config jobs/pretrain_retriever_interaction.yaml (runs/interaction/<hash>/)"
    if a.cmd in ("run", "linear"):
        require((a.data / "interaction.json", cache))
    else:
        require(*((f, "fusion_levers.py run DATA FOLDER") for f in a.folders))
    if a.cmd == "linear":
        return linear(a.data, a.scene_encoder or _encoder_of(a.data), a.top)
    if a.cmd == "run":
        encoder = a.scene_encoder or _encoder_of(a.data)
        run(a.data, a.out, json.loads(a.overrides), encoder)
    else:
        table(a.folders, a.scaling, a.series)


def _encoder_of(data: Path) -> Path:
    """The scene encoder an interaction cache was collected with, from the package or a cache."""
    from mart_dist.jobs.scene_encoder import SHIPPED

    wanted = json.loads((data / "interaction.json").read_text())["identity"]["encoder"]
    path = SHIPPED / wanted
    if not path.exists():
        raise SystemExit(f"{data}: its encoder {wanted} is not shipped; pass its folder as scene_encoder")
    return path


if __name__ == "__main__":
    main()
