"""``mart <job> --config configs/<job>.yaml``: every job validates its config before any work."""
from __future__ import annotations

import argparse
import sys

from .config import (
    BuildMemoryConfig,
    CollectConfig,
    ConfigError,
    ReferenceEffectConfig,
    SweepConfig,
    TrainRetrieverConfig,
    load_config,
)
from .errors import JobFailed
from .schemas import SchemaError


def _build_memory(cfg: BuildMemoryConfig) -> None:
    from .memory import build_memory, format_summary

    summaries = build_memory(cfg)
    print(f"\nexpert memory written to {cfg.output_dir}")
    print(format_summary(summaries))
    test = next(s for s in summaries if s.split == "test")
    print(f"abstraction on the test memory: {test.mean_steps:.2f} steps -> {test.mean_milestones:.2f} milestones")


def _reference_effect(cfg: ReferenceEffectConfig) -> None:
    from .reference_effect import format_results, output_dir, run_reference_effect, save_results

    results = run_reference_effect(cfg)
    plot = save_results(results, output_dir(cfg))
    print(f"\nreference-following explorer on the {cfg.split} split, {cfg.repeats} repeats per task")
    print(format_results(results))
    print(f"plot and figures: {plot.parent}")


def _collect_preferences(cfg: CollectConfig) -> None:
    from .rollout.collect import collect_preferences, format_summary

    summary = collect_preferences(cfg)
    print(f"\npreference collection in {cfg.output_dir}")
    print(format_summary(summary))


def _train_retriever(cfg: TrainRetrieverConfig) -> None:
    from .train.job import format_summary, train_retriever

    summary = train_retriever(cfg)
    print(f"\nretriever trained; scorer saved in {cfg.output_dir / 'scorer'}")
    print(format_summary(summary))


def _sweep_retriever(cfg: SweepConfig) -> None:
    from .train.sweep import format_table, run_sweep

    print(format_table(run_sweep(cfg)))


JOBS = {
    "sweep-retriever": (SweepConfig, _sweep_retriever),
    "train-retriever": (TrainRetrieverConfig, _train_retriever),
    "collect-preferences": (CollectConfig, _collect_preferences),
    "build-memory": (BuildMemoryConfig, _build_memory),
    "reference-effect": (ReferenceEffectConfig, _reference_effect),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mart", description=__doc__)
    parser.add_argument("job", choices=sorted(JOBS))
    parser.add_argument("--config", required=True, help="YAML config of the job")
    args = parser.parse_args(argv)
    cls, run = JOBS[args.job]
    try:
        cfg = load_config(args.config, cls)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        run(cfg)
    except (SchemaError, ValueError) as e:  # bad input data: named file, field, value
        print(f"error: {e}", file=sys.stderr)
        return 2
    except JobFailed as e:  # a job that started and failed (its message says what was kept)
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
