"""``mart <job> --config configs/<job>.yaml``: every job validates its config before any work.

``mart pipeline`` runs every stage (``--preset smoke`` reads configs/pipeline_smoke.yaml,
``--fresh`` starts over); ``mart ui`` serves the MLflow UI of a run folder on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from .config import (
    BuildMemoryConfig,
    CollectConfig,
    EvaluateConfig,
    PretrainConfig,
    ReferenceEffectConfig,
    SweepConfig,
    TrainRetrieverConfig,
    load_config,
)
from .errors import InputError, JobFailed


def _build_memory(cfg: BuildMemoryConfig) -> None:
    from .jobs.build_memory import build_memory, format_summary

    summaries = build_memory(cfg)
    print(f"\nexpert memory written to {cfg.output_dir}")
    print(format_summary(summaries))
    test = next(s for s in summaries if s.split == "test")
    print(f"abstraction on the test memory: {test.mean_steps:.2f} steps -> {test.mean_milestones:.2f} milestones")


def _reference_effect(cfg: ReferenceEffectConfig) -> None:
    from .jobs.reference_effect import format_results, output_dir, run_reference_effect, save_results

    results = run_reference_effect(cfg)
    plot = save_results(results, output_dir(cfg))
    print(f"\nreference-following explorer on the {cfg.split} split, {cfg.repeats} repeats per task")
    print(format_results(results))
    print(f"plot and figures: {plot.parent}")


def _collect_preferences(cfg: CollectConfig) -> None:
    from .jobs.collect import collect_preferences, format_summary

    summary = collect_preferences(cfg)
    print(f"\npreference collection in {cfg.output_dir}")
    print(format_summary(summary))


def _pretrain_retriever(cfg: PretrainConfig) -> None:
    from .jobs.pretrain import pretrain_retriever, pretrained_scorer
    from .jobs.train import format_summary

    summary = pretrain_retriever(cfg)
    print(f"\nscorer pretrained on generated scenes; fine-tune from it with model.init_from: {pretrained_scorer(cfg.output_dir)}")
    print(format_summary(summary))


def _train_retriever(cfg: TrainRetrieverConfig) -> None:
    from .jobs.train import format_summary, train_retriever

    summary = train_retriever(cfg)
    print(f"\nretriever trained; scorer saved in {cfg.output_dir / 'scorer'}")
    print(format_summary(summary))


def _sweep_retriever(cfg: SweepConfig) -> None:
    from .jobs.sweep import format_table, run_sweep

    print(format_table(run_sweep(cfg)))


def _evaluate(cfg: EvaluateConfig) -> None:
    from .jobs.evaluate import evaluate

    evaluate(cfg)
    _print_evaluation(cfg.output_dir)


def _print_evaluation(out: Path) -> None:
    out = Path(out)
    print(f"\nresults on unseen tasks ({out / 'results.json'}):")
    print((out / "results.md").read_text())
    print(f"plots: {out / 'sr_by_method.png'}, {out / 'figure2.png'}")


def _pipeline(cfg, fresh: bool = False) -> None:
    from .jobs.pipeline import run_pipeline

    summary = run_pipeline(cfg, fresh=fresh)
    print("\nstage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in summary["timings"].items()))
    _print_evaluation(summary["evaluation_dir"])
    root = Path(cfg.output_dir)
    print(f"MLflow runs (one per stage) in {root / 'mlflow.db'}; open the UI with: mart ui --root {root}")


def ui(root: Path, port: int) -> int:
    """The MLflow UI on 127.0.0.1 against ``root``'s tracking store (sqlite + artifact folder)."""
    store = root / "mlflow.db"
    if not store.exists():
        print(f"error: {store}: no MLflow store here (run a job with mlflow enabled first)", file=sys.stderr)
        return 2
    uri = f"sqlite:///{store.resolve()}"
    print(f"MLflow UI: http://127.0.0.1:{port}  (store {uri}; Ctrl-C stops it)", flush=True)
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port)]
    try:
        return subprocess.call(cmd)
    except KeyboardInterrupt:
        return 0


def _dry_run(cfg: CollectConfig | EvaluateConfig) -> None:
    from .jobs.collect import dry_run as collection_dry_run
    from .jobs.evaluate import dry_run as evaluation_dry_run

    print((evaluation_dry_run if isinstance(cfg, EvaluateConfig) else collection_dry_run)(cfg))


JOBS = {
    "sweep-retriever": (SweepConfig, _sweep_retriever),
    "pretrain-retriever": (PretrainConfig, _pretrain_retriever),
    "train-retriever": (TrainRetrieverConfig, _train_retriever),
    "collect-preferences": (CollectConfig, _collect_preferences),
    "build-memory": (BuildMemoryConfig, _build_memory),
    "reference-effect": (ReferenceEffectConfig, _reference_effect),
    "evaluate": (EvaluateConfig, _evaluate),
}


def main(argv: list[str] | None = None) -> int:
    from .jobs.pipeline import PipelineConfig

    parser = argparse.ArgumentParser(prog="mart", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("job", choices=sorted([*JOBS, "pipeline", "ui"]))
    parser.add_argument("--config", help="YAML config of the job (pipeline: default configs/pipeline.yaml)")
    parser.add_argument("--preset", help="pipeline: configs/pipeline_<preset>.yaml")
    parser.add_argument("--fresh", action="store_true", help="pipeline: delete its output folder and start over")
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="collect-preferences, evaluate with an MLLM agent: print the requests, images and tokens they would "
        "need, send nothing",
    )
    parser.add_argument("--root", type=Path, default=Path("runs/pipeline"), help="ui: the run folder holding mlflow.db")
    parser.add_argument("--port", type=int, default=5000, help="ui: port on 127.0.0.1")
    args = parser.parse_args(argv)
    if args.job == "ui":
        return ui(args.root, args.port)
    if args.job == "pipeline":
        cls, run = PipelineConfig, lambda c: _pipeline(c, args.fresh)
        if args.preset and args.config:
            parser.error("give --config or --preset, not both")
        args.config = args.config or (f"configs/pipeline_{args.preset}.yaml" if args.preset else "configs/pipeline.yaml")
    else:
        if not args.config:
            parser.error(f"{args.job} needs --config")
        cls, run = JOBS[args.job]
        if args.dry_run:
            if args.job not in ("collect-preferences", "evaluate"):
                parser.error("--dry-run applies to collect-preferences and evaluate")
            run = _dry_run
    # errors by kind (mart_dist.errors): bad config or input data -> 2; a job that failed -> 1 with
    # its message; anything else is a bug and leaves with its traceback (exit 1)
    try:
        run(load_config(args.config, cls))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except JobFailed as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
