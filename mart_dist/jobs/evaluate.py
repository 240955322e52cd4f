"""Stage 4: retrieval methods on unseen tasks, measured by rollouts (paper section 4, tables 1-3).

Three resumable phases, all episodes on the collection's Ray rollout actors (same fault
handling, infra errors excluded from every metric)::

    probe/        K references x a few repeats per task (the Oracle's choice and figure 2's SR),
                  plus the plain agent (PA) on the evaluation's own start seeds; PA's repeat-r
                  episode gives that repeat's o_1, the observation every retriever is queried with
    retrievals.parquet   per memory protocol, every method's full ranking of the candidates for
                  every (task, repeat)
    rollouts/     per (task, repeat, method's top-1 reference) one episode, on the same start
                  seeds as PA (methods and protocols that pick the same reference share it)
    results.parquet, results.json, results.md, sr_by_method.png, figure2.png, method_labels.json (what LP and SL judged with)

Memory protocols (``protocols``): ``with_own`` is the paper's (the test memory holds each test
task's own expert trajectory); ``novel_task`` removes the task's own trajectory from its
candidates (the task has not been done in this home before). Retrieval runs once per query over
the whole memory and each protocol ranks its candidates from the same scores.

Each repeat starts elsewhere, so each repeat retrieves from its own o_1. The memory holds
whole-task trajectories, so one retrieval per episode serves all its sub-tasks; the paper's
AI2-THOR memory holds sub-task trajectories and retrieves per sub-task. The Oracle is chosen on
probe seeds (the ``coverage`` probe holds every candidate that matters under either protocol)
and evaluated on the evaluation's seeds, so it is not flattered by the noise that selected it.
``differences`` compare MART with RAP, PA and the Oracle by a paired task bootstrap.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import schemas
from ..config import EvaluateConfig
from ..methods import COMPARED, METHODS, PROPOSED
from ..metrics import paired_difference, per_task, summarise
from ..preferences import sr_table
from ..profiling import phase
from ..records import EpisodeRecord, Task, Trajectory
from ..retrieval.actors import TaskQueries, rank_all
from ..retrieval.data import start_observations
from ..retrieval.retrievers import Query
from ..retrieval.stage1.index import load_for
from ..rollout.plan import PlannedEpisode, episode_id, make_plan
from ..rollout.pool import RolloutPool, usage_totals
from ..rollout.spec import RolloutSpec
from ..seeds import stable_seed
from ..tracking import mlflow_run


def evaluate(cfg: EvaluateConfig) -> dict[str, dict[str, dict]]:
    """{protocol: {method: metrics}}; also writes results.json with the paired differences."""
    out = Path(cfg.output_dir)
    cfg = registered_scorer(cfg)
    params = cfg.model_dump(mode="json")
    with mlflow_run(cfg.mlflow, out.parent, params, default_name=f"evaluate-{out.parent.name}") as run:
        pool = RolloutPool(rollout_spec(cfg))
        tasks = pool.tasks[: cfg.max_tasks]
        with phase("probe"):
            probe_rows, _ = pool.run(probe_plan(cfg, tasks, pool.memory), out / "probe", desc="probe")
        measured = [r for r in probe_rows if r.reference_id is not None]
        probe_sr = sr_table(measured)
        schemas.write_table("sr", probe_sr, out / "probe" / "sr.parquet")
        with phase("retrieval"):
            rankings = retrieve(cfg, tasks, probe_sr, mean_steps(measured, cfg.episode.horizon_per_subtask), out)
        if not (out / "abstention.json").exists():  # rankings kept from a run before it was written
            calibration(cfg, out)
        plan, assigned = rollout_plan(cfg, tasks, rankings)
        with phase("method rollouts"):
            rows, _ = pool.run(plan, out / "rollouts") if plan else ([], None)
        by_id = {r.episode_id: r for r in [*probe_rows, *rows]}
        horizon = cfg.episode.horizon_per_subtask
        episodes = {p: {m: [by_id[e] for e in ids if e in by_id] for m, ids in by_m.items()} for p, by_m in assigned.items()}
        results = {p: {m: summarise(eps, horizon) for m, eps in by_m.items()} for p, by_m in episodes.items()}
        differences = {p: mart_differences(by_m, horizon) for p, by_m in episodes.items()}
        corr = figure2(probe_sr, rankings[cfg.protocols[0]], out / "figure2.png")
        quality = retrieval_quality(cfg, tasks, pool.memory, rankings)
        save_results(results, differences, corr, out, lm_base(cfg), quality)
        usage = usage_totals([*probe_rows, *rows])
        if usage["mllm_requests"]:  # what the MLLM agent cost, and how often its judge disagreed with the verifier
            (out / "mllm_usage.json").write_text(json.dumps(usage, indent=2))
        if run is not None:
            _log_to_mlflow(results, differences, corr, out, usage, quality)
    return results


def calibration(cfg: EvaluateConfig, out: Path) -> dict | None:
    """MART+Abstain's threshold and what it was chosen on, computed once here for every ranking
    actor and kept in ``abstention.json`` (None: no calibrated abstention)."""
    if "MART+Abstain" not in cfg.methods or cfg.abstain_calibration_dir is None:
        return None
    from ..retrieval.factory import abstention, stage1_embedder

    found = abstention(cfg, stage1_embedder(cfg))
    (out / "abstention.json").write_text(json.dumps(found, indent=2))
    return found


def retrieval_quality(cfg: EvaluateConfig, tasks: list[Task], memory: list[Trajectory], rankings) -> dict:
    """protocol -> method -> {top1_same_scene, recall_at_8, abstain_rate}: for every method
    that ranks the whole memory (the Oracle ranks only what the probe measured)."""
    from ..retrieval.quality import same_scene_quality

    scene_of_traj = {t.traj_id: t.scene_id for t in memory}
    scene_of_task = {t.task_id: t.scene_id for t in tasks}
    out: dict = {}
    for protocol in cfg.protocols:
        for m in cfg.methods:
            method = METHODS[m]
            if method.ranking is None or method.role == "bound" or method.reference_form != "abstraction":
                continue
            by_q = rankings[protocol][method.ranking]
            q = same_scene_quality(by_q, scene_of_task, scene_of_traj, k=8)
            q["abstain_rate"] = float(np.mean([bool(r) and r[0][0] is None for r in by_q.values()])) if by_q else 0.0
            out.setdefault(protocol, {})[m] = q
    return out


def rollout_spec(cfg: EvaluateConfig) -> RolloutSpec:
    return RolloutSpec.of_job(cfg)


def mart_differences(episodes: dict[str, list[EpisodeRecord]], horizon: int) -> dict[str, dict]:
    """MART - X in SR per compared method X: mean difference and 95% paired task-bootstrap interval."""
    if PROPOSED not in episodes:
        return {}
    mart = per_task(episodes[PROPOSED], horizon)
    out = {}
    for other in COMPARED:
        if other in episodes:
            theirs = per_task(episodes[other], horizon)
            common = sorted(set(mart) & set(theirs))
            diff, lo, hi = paired_difference([mart[t]["sr"] for t in common], [theirs[t]["sr"] for t in common])
            out[f"{PROPOSED}-{other}"] = {"diff": diff, "lo": lo, "hi": hi, "n_tasks": len(common)}
    return out


def lm_base(cfg: EvaluateConfig) -> str | None:
    """What LP and SL judge with, where it is not the paper's LLaVA: the base model's own LM head
    is random for the local model, and the fusion scorer's text tower answers zero-shot."""
    from ..retrieval.factory import scorer_meta

    try:
        base, model_cfg = scorer_meta(cfg.scorer_dir)
    except FileNotFoundError:
        return None
    if model_cfg.backbone == "text_fusion":
        return "MiniLM tower, zero-shot"
    return "untrained base" if model_cfg.model_name_or_path is None else None


def dry_run(cfg: EvaluateConfig) -> str:
    """What an MLLM evaluation would cost; runs and sends nothing. Retrieval has not run, so each
    method's rollouts are costed with the task's own memory trajectory as the retrieved reference."""
    pool = RolloutPool(rollout_spec(cfg))
    tasks = pool.tasks[: cfg.max_tasks]
    own = {t.task_id: t.traj_id for t in pool.memory}
    retrieving = [METHODS[m] for m in cfg.methods if METHODS[m].ranking]
    proxy = [
        _episode(cfg, t.task_id, own.get(t.task_id), r, m.reference_form)
        for m in retrieving
        for t in tasks
        for r in range(cfg.repeats)
    ]
    return pool.estimate(probe_plan(cfg, tasks, pool.memory) + proxy).format(cfg.mllm)


def eval_seed(cfg: EvaluateConfig, task_id: str, repeat: int) -> int:
    return stable_seed(cfg.seed, "evaluate", task_id, repeat)


def _episode(cfg: EvaluateConfig, task_id: str, ref: str | None, repeat: int, form: str = "abstraction") -> PlannedEpisode:
    seed = eval_seed(cfg, task_id, repeat)
    return PlannedEpisode(episode_id(task_id, ref, repeat, seed, form), task_id, ref, repeat, seed, form)


def probe_plan(cfg: EvaluateConfig, tasks: list[Task], memory: list[Trajectory]) -> list[PlannedEpisode]:
    """K probe references x probe repeats (probe seeds) + PA x R (evaluation seeds)."""
    measured = [e for e in make_plan(tasks, memory, cfg.probe) if e.reference_id is not None]
    return measured + [_episode(cfg, t.task_id, None, r) for t in tasks for r in range(cfg.repeats)]


def mean_steps(rows: list[EpisodeRecord], horizon: int) -> dict[tuple[str, str], float]:
    """(task, reference) -> mean AS of its valid probe episodes (failures at the limit)."""
    acc: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        if r.valid:
            acc.setdefault((r.task_id, r.reference_id), []).append(r.steps_or_limit(horizon))
    return {k: float(np.mean(v)) for k, v in acc.items()}


def registered_scorer(cfg: EvaluateConfig) -> EvaluateConfig:
    """``scorer_dir: models:/<name>/<version>``: the registered scorer, fetched from the tracking
    store's registry into ``<output_dir>/registered_scorer/`` (once); a folder is kept as it is."""
    uri = str(cfg.scorer_dir)
    if not uri.startswith("models:/"):
        return cfg
    from ..retrieval.registry import fetch_scorer
    from ..tracking import tracking_uri

    store = tracking_uri(cfg.mlflow, Path(cfg.output_dir).parent)
    return cfg.model_copy(update={"scorer_dir": fetch_scorer(uri, store, Path(cfg.output_dir) / "registered_scorer")})


def retrieve(cfg: EvaluateConfig, tasks: list[Task], probe_sr: list[dict], probe_steps: dict, out: Path) -> dict:
    """protocol -> method -> (task, repeat) -> ranking; kept in retrievals.parquet and reused when
    the inputs are the same. Every query is scored once over the whole memory; each protocol
    ranks its own candidates from those scores."""
    path, ident_path = out / "retrievals.parquet", out / "retrievals.json"
    needed = sorted({METHODS[m].ranking for m in cfg.methods if METHODS[m].ranking})
    ident = {
        "version": 2,
        "scorer": str(Path(cfg.scorer_dir).resolve()),
        "scorer_mtime": _mtime(cfg.scorer_dir),
        "methods": needed,
        "protocols": cfg.protocols,
        "tasks": [t.task_id for t in tasks],
        "repeats": cfg.repeats,
        "top_k": cfg.top_k,
        "rap": cfg.rap.model_dump(mode="json"),
        "probe": cfg.probe.model_dump(mode="json"),
        "scene_encoder": str(Path(cfg.scene_encoder).resolve()) if cfg.scene_encoder else None,
        "scene_encoder_mtime": _mtime(cfg.scene_encoder) if cfg.scene_encoder else None,
        "stage1_images": cfg.stage1_images,
        "rerank_k": cfg.rerank_k,
        "memory_index": str(Path(cfg.memory_index).resolve()) if cfg.memory_index else None,
        "memory_index_mtime": _mtime(cfg.memory_index) if cfg.memory_index else None,
        "stage1_candidates": cfg.stage1_candidates,
        "keep_ranks": cfg.keep_ranks,
        "abstain_calibration": str(cfg.abstain_calibration_dir) if cfg.abstain_calibration_dir else None,
    }
    if path.exists() and ident_path.exists() and json.loads(ident_path.read_text()) == ident:
        return _rankings_from_rows(schemas.read_table("retrievals", path).to_pylist())
    memory = schemas.read_records("memory", Path(cfg.memory_dir) / "memory" / f"{cfg.split}.parquet", Trajectory)
    if cfg.memory_index is not None:
        load_for(cfg.memory_index, [t.traj_id for t in memory])  # a stale index fails here, not in an actor
    starts = start_observations(out / "probe", per_repeat=True)  # a repeat without o_1: its PA episode was an infra error
    items = [TaskQueries(t, [_query(t, starts.get((t.task_id, r))) for r in range(cfg.repeats)]) for t in tasks]
    rankings = rank_all(cfg, needed, probe_sr, probe_steps, memory, items, calibration(cfg, out))
    rows = [
        {"protocol": p, "method": m, "task_id": t, "repeat": rep, "reference_id": ref, "rank": i, "score": s}
        for p, by_m in rankings.items()
        for m, by_q in by_m.items()
        for (t, rep), ranking in by_q.items()
        for i, (ref, s) in enumerate(ranking)
    ]
    schemas.write_table("retrievals", rows, path)
    ident_path.write_text(json.dumps(ident, indent=2))
    return rankings


def _query(task: Task, start: tuple | None) -> Query | None:
    return Query(task, *start) if start else None


def _mtime(path: Path) -> float:
    files = [p for p in Path(path).rglob("*") if p.is_file()]
    return max((p.stat().st_mtime for p in files), default=0.0)


def _rankings_from_rows(rows: list[dict]) -> dict:
    out: dict = {}
    for r in sorted(rows, key=lambda r: (r["protocol"], r["method"], r["task_id"], r["repeat"], r["rank"])):
        by_q = out.setdefault(r["protocol"], {}).setdefault(r["method"], {})
        by_q.setdefault((r["task_id"], r["repeat"]), []).append((r["reference_id"], r["score"]))
    return out


def rollout_plan(
    cfg: EvaluateConfig, tasks: list[Task], rankings
) -> tuple[list[PlannedEpisode], dict[str, dict[str, list[str]]]]:
    """The unique episodes to run and, per protocol and method, the episode ids that measure it.
    A reference of None (PA, or MART abstaining) is PA's own episode of that repeat."""
    plan: dict[str, PlannedEpisode] = {}
    assigned: dict[str, dict[str, list[str]]] = {p: {m: [] for m in cfg.methods} for p in cfg.protocols}
    for protocol in cfg.protocols:  # config order, not the order rankings were read back in: the plan must not change
        by_method = rankings[protocol]
        for m in cfg.methods:
            method = METHODS[m]
            for task in tasks:
                for r in range(cfg.repeats):
                    ranking = by_method[method.ranking][(task.task_id, r)] if method.ranking else [(None, 0.0)]
                    if not ranking:
                        continue  # e.g. the Oracle for a task the probe could not measure
                    ref = ranking[0][0]
                    ep = _episode(cfg, task.task_id, ref, r, method.reference_form if ref else "abstraction")
                    assigned[protocol][m].append(ep.episode_id)
                    if ref is not None:
                        plan.setdefault(ep.episode_id, ep)
    return list(plan.values()), assigned


def figure2(probe_sr: list[dict], rankings, path: Path) -> dict[str, float]:
    """SR of probed (task, reference) pairs against similarity and against the MART score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(m, label) for m, label in (("RAP", "embedding similarity (RAP)"), (PROPOSED, "MART score")) if m in rankings]
    corr: dict[str, float] = {}
    if not panels:
        return corr
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for ax, (m, label) in zip(axes[0], panels):
        score = {(t, ref): s for (t, rep), ranking in rankings[m].items() if rep == 0 for ref, s in ranking if ref}
        pts = [
            (score[(r["task_id"], r["reference_id"])], r["sr"])
            for r in probe_sr
            if r["sr"] is not None and (r["task_id"], r["reference_id"]) in score
        ]
        if len(pts) < 3:
            continue
        x, y = np.array(pts).T
        r_xy = float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else float("nan")
        corr[m] = r_xy
        ax.scatter(x, y + np.random.default_rng(0).uniform(-0.02, 0.02, y.size), s=6, alpha=0.35)
        if x.std() > 0:
            slope, icpt = np.polyfit(x, y, 1)
            xs = np.linspace(x.min(), x.max(), 50)
            ax.plot(xs, slope * xs + icpt, color="tab:red")
        ax.set_xlabel(label)
        ax.set_ylabel("success rate with this reference")
        ax.set_title(f"{m}: Pearson r = {r_xy:.3f} (n = {len(pts)})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return corr


def save_results(
    results: dict[str, dict[str, dict]],
    differences: dict,
    corr: dict[str, float],
    out: Path,
    base: str | None = None,
    quality: dict | None = None,
) -> None:
    rows = [{"protocol": p, "method": m, **r} for p, by_m in results.items() for m, r in by_m.items()]
    schemas.write_table("results", rows, out / "results.parquet")
    keys = ("sr", "sr_sub", "as", "as_sub")
    compact = {
        p: {
            m: {
                **{k: r[k] for k in keys},
                **{f"{k}_{b}": r[f"{k}_{b}"] for k in keys for b in ("lo", "hi")},
                "n_tasks": r["n_tasks"],
                "n_episodes": r["n_episodes"],
            }
            for m, r in by_m.items()
        }
        for p, by_m in results.items()
    }
    compact["differences"] = differences
    compact["retrieval"] = quality or {}
    (out / "results.json").write_text(json.dumps(compact, indent=2))
    (out / LABELS_FILE).write_text(json.dumps({"lm_base": base}))  # what LP and SL judged with (method_label)
    tables = [
        f"### memory protocol: {p}\n\n"
        + format_results(by_m, differences.get(p), base)
        + format_quality((quality or {}).get(p, {}), base)
        for p, by_m in results.items()
    ]
    (out / "results.md").write_text(
        "\n\n".join(tables)
        + ("\n\nfigure 2, Pearson r of SR with: " + ", ".join(f"{m} {v:.3f}" for m, v in corr.items()) if corr else "")
        + "\n"
    )
    _plot_sr(results, out / "sr_by_method.png", base)


LABELS_FILE = "method_labels.json"


def method_label(method: str, base: str | None) -> str:
    """LP and SL read the base model's LM head: say what judged in its place (:func:`lm_base`)."""
    return f"{method} ({base})" if base and METHODS[method].lm_head else method


def format_quality(quality: dict[str, dict], base: str | None = None) -> str:
    """Retrieval quality of the methods that rank the memory (no rollouts needed)."""
    if not quality:
        return ""
    lines = [
        "",
        "",
        "| retrieval | " + " | ".join(method_label(m, base) for m in quality) + " |",
        "|---|" + "---|" * len(quality),
    ]
    for key, label in (
        ("top1_same_scene", "top-1 same home ↑"),
        ("recall_at_8", "same home in top 8 ↑"),
        ("abstain_rate", "abstains"),
    ):
        lines.append(f"| {label} | " + " | ".join(f"{q[key]:.3f}" for q in quality.values()) + " |")
    return "\n".join(lines)


def format_results(results: dict[str, dict], differences: dict | None = None, base: str | None = None) -> str:
    """The paper's table layout: metrics as rows, methods as columns, 95% task intervals; then
    MART's paired differences."""
    methods = [m for m in METHODS if m in results]
    lines = ["| metric | " + " | ".join(method_label(m, base) for m in methods) + " |", "|---|" + "---|" * len(methods)]
    for key, label, fmt in (
        ("sr", "SR ↑", ".3f"),
        ("sr_sub", "SR-Sub ↑", ".3f"),
        ("as", "AS ↓", ".1f"),
        ("as_sub", "AS-Sub ↓", ".1f"),
    ):
        cells = [f"{results[m][key]:{fmt}} [{results[m][f'{key}_lo']:{fmt}}, {results[m][f'{key}_hi']:{fmt}}]" for m in methods]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append(
        "| tasks / episodes | " + " | ".join(f"{results[m]['n_tasks']} / {results[m]['n_episodes']}" for m in methods) + " |"
    )
    if differences:
        lines.append("")
        lines.append(
            "SR differences (paired task bootstrap, 95%): "
            + ", ".join(f"{k} {d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" for k, d in differences.items())
        )
    return "\n".join(lines)


def _plot_sr(results: dict[str, dict[str, dict]], path: Path, base: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    protocols = list(results)
    fig, axes = plt.subplots(1, len(protocols), figsize=(7.5 * len(protocols), 4.2), squeeze=False)
    for ax, protocol in zip(axes[0], protocols):
        by_m = results[protocol]
        methods = [m for m in METHODS if m in by_m]
        sr = np.array([by_m[m]["sr"] for m in methods])
        err = np.array([[by_m[m]["sr"] - by_m[m]["sr_lo"] for m in methods], [by_m[m]["sr_hi"] - by_m[m]["sr"] for m in methods]])
        colours = [{"ours": "tab:green", "bound": "tab:grey", "baseline": "tab:blue"}[METHODS[m].role] for m in methods]
        ax.barh(range(len(methods)), np.nan_to_num(sr), xerr=np.nan_to_num(err), capsize=3, color=colours)
        ax.set_yticks(range(len(methods)), [method_label(m, base) for m in methods], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("SR (95% task bootstrap)")
        ax.set_xlim(0, 1)
        ax.set_title(f"Success rate on unseen tasks: {protocol}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def metric_key(method: str) -> str:
    """MLflow metric names allow [A-Za-z0-9_ ./-]: 'Sim+FTM' -> 'Sim_FTM'."""
    return "".join(c if c.isalnum() or c in "_-./" else "_" for c in method)


def _log_to_mlflow(
    results: dict, differences: dict, corr: dict[str, float], out: Path, usage: dict[str, int], quality: dict
) -> None:
    import mlflow
    import pandas as pd

    metrics = {
        f"{p}.{metric_key(m)}.{k}": float(v)
        for p, by_m in results.items()
        for m, r in by_m.items()
        for k, v in r.items()
        if np.isfinite(v)
    }
    metrics.update(
        {
            f"{p}.{metric_key(k)}.{b}": float(d[b])
            for p, by_k in differences.items()
            for k, d in by_k.items()
            for b in ("diff", "lo", "hi")
            if np.isfinite(d[b])
        }
    )
    metrics.update({f"figure2_r_{metric_key(m)}": v for m, v in corr.items() if np.isfinite(v)})
    metrics.update(
        {
            f"{p}.{metric_key(m)}.retrieval.{k}": float(v)
            for p, by_m in quality.items()
            for m, q in by_m.items()
            for k, v in q.items()
            if k != "n_queries" and np.isfinite(v)
        }
    )
    if usage["mllm_requests"]:
        metrics.update({f"mllm.{k}": float(v) for k, v in usage.items()})
    mlflow.log_metrics(metrics)
    mlflow.log_table(
        pd.DataFrame([{"protocol": p, "method": m, **r} for p, by_m in results.items() for m, r in by_m.items()]),
        "results_table.json",
    )
    for name in (
        "results.json",
        "results.md",
        "results.parquet",
        "sr_by_method.png",
        "figure2.png",
        "retrievals.parquet",
        "mllm_usage.json",
        "abstention.json",
    ):
        if (out / name).exists():
            mlflow.log_artifact(str(out / name))
