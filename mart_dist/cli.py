"""mart: MART (MLLM as ReTriever) at cluster scale.

Every job reads one YAML config (jobs/<job>.yaml) and validates it before any work; dotted
key=value arguments override its fields (plan.repeats=2), validated exactly like the file.

  mart pipeline --preset smoke           every stage on a tiny benchmark (about 2 minutes)
  mart pipeline train.optim.epochs=4     the default pipeline, with an override
  mart ui --root runs/pipeline           review the runs in the MLflow UI
  mart config pipeline                   every field of a job's config: type, default, meaning
"""

from __future__ import annotations

import argparse
import inspect
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from operator import attrgetter
from pathlib import Path

from .config import (
    BuildMemoryConfig,
    CollectConfig,
    EvaluateConfig,
    IndexMemoryConfig,
    PretrainConfig,
    ReferenceEffectConfig,
    SceneEncoderConfig,
    SweepConfig,
    TrainRetrieverConfig,
    load_config,
)
from .console import quiet, say
from .errors import InputError, JobFailed
from .tracking import run_context


def _build_memory(cfg: BuildMemoryConfig, retry_dropped: bool = False) -> None:
    from .jobs.build_memory import build_memory, format_summary

    summaries = build_memory(cfg, retry_dropped)
    say(f"\nexpert memory written to {cfg.output_dir}")
    say(format_summary(summaries))
    for s in summaries:
        for task_id, reason in s.first_dropped:
            say(f"dropped ({s.split}) {task_id}: {reason}")
        if s.dropped > len(s.first_dropped):
            say(f"... and {s.dropped - len(s.first_dropped)} more {s.split} tasks: {cfg.output_dir}/expert/{s.split}/episodes")
    test = next(s for s in summaries if s.split == "test")
    say(f"abstraction on the test memory: {test.mean_steps:.2f} steps -> {test.mean_milestones:.2f} milestones")


def _reference_effect_folder(cfg: ReferenceEffectConfig) -> Path:
    from .jobs.reference_effect import output_dir

    return output_dir(cfg)


def _reference_effect(cfg: ReferenceEffectConfig) -> None:
    from .jobs.reference_effect import format_results, output_dir, run_reference_effect, save_results

    results = run_reference_effect(cfg)
    plot = save_results(results, output_dir(cfg))
    say(f"\nreference-following explorer on the {cfg.split} split, {cfg.repeats} repeats per task")
    say(format_results(results))
    say(f"plot and figures: {plot.parent}")


def _collect_preferences(cfg: CollectConfig) -> None:
    from .jobs.collect import collect_preferences, format_summary

    summary = collect_preferences(cfg)
    say(f"\npreference collection in {cfg.output_dir}")
    say(format_summary(summary))


def _pretrain_retriever(cfg: PretrainConfig) -> None:
    from .jobs.pretrain import pretrain_retriever, pretrained_scorer
    from .jobs.train import format_summary

    summary = pretrain_retriever(cfg)
    say(f"\nscorer pretrained on generated scenes; fine-tune from it with model.init_from: {pretrained_scorer(cfg.output_dir)}")
    say(format_summary(summary))


def _pretrain_scene_encoder(cfg: SceneEncoderConfig) -> None:
    import json

    from .jobs.scene_encoder import pretrain_scene_encoder
    from .retrieval.stage1.encoder import META_FILE

    path = pretrain_scene_encoder(cfg)
    history = json.loads((path / META_FILE).read_text())["history"]
    say(f"\nscene encoder in {path} (evaluate/collect: scene_encoder: {path})")
    for point in (history[0], history[-1]):
        say("  step {:>5}: ".format(point["step"]) + ", ".join(f"{k} {v:.3f}" for k, v in point.items() if "." in k))


def _index_memory(cfg: IndexMemoryConfig) -> None:
    from .jobs.index_memory import index_memory

    for r in index_memory(cfg):
        say(
            f"index of {r['split']}: {r['trajectories']} trajectories ({r['mode']}), {r['added']} added, "
            f"{r['removed']} removed, {r['seconds']} s -> {r['path']}"
        )


def _train_retriever(cfg: TrainRetrieverConfig) -> None:
    from .jobs.train import format_summary, train_retriever

    summary = train_retriever(cfg)
    say(f"\nretriever trained; scorer saved in {cfg.output_dir / 'scorer'}")
    say(format_summary(summary))


def _sweep_retriever(cfg: SweepConfig) -> None:
    from .jobs.sweep import format_table, run_sweep

    say(format_table(run_sweep(cfg)))


def _evaluate(cfg: EvaluateConfig) -> None:
    from .jobs.evaluate import evaluate

    evaluate(cfg)
    _print_evaluation(cfg.output_dir)


def _print_evaluation(out: Path) -> None:
    out = Path(out)
    say(f"\nresults on unseen tasks ({out / 'results.json'}):")
    say((out / "results.md").read_text())
    say(f"plots: {out / 'sr_by_method.png'}, {out / 'figure2.png'}")


def _pipeline(cfg, command: str | None = None) -> None:
    from .jobs.pipeline import run_pipeline

    summary = run_pipeline(cfg, log=say, command=command)
    say("\nstage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in summary["timings"].items()))
    _print_evaluation(summary["evaluation_dir"])
    root = Path(cfg.output_dir)
    say(f"MLflow: one pipeline run, a nested run per stage, in {root / 'mlflow.db'}; open the UI with: mart ui --root {root}")


def ui(root: Path, port: int, host: str = "127.0.0.1", workers: int = 1) -> int:
    """The MLflow UI against ``root``'s tracking store, opening on the runs. The server runs in
    its own process group; SIGINT or SIGTERM stops that whole group (uvicorn workers included).
    One uvicorn worker by default: one person reviews a run, and each of MLflow's default 4
    imports the whole server (the UI came up in 13 s with 1, 23 s with 2, on 2 busy cores)."""
    from .tracking import mark_experiments_for_training, runs_url

    store = root / "mlflow.db"
    if not store.exists():
        print(f"error: {store}: no MLflow store here (run a job with mlflow enabled first)", file=sys.stderr)
        return 2
    uri = f"sqlite:///{store.resolve()}"
    experiment = mark_experiments_for_training(uri)
    print(f"MLflow UI: {runs_url(host, port, experiment)}  (store {uri}; Ctrl-C stops it)", flush=True)
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--backend-store-uri",
        uri,
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]
    server = subprocess.Popen(cmd, start_new_session=True)
    stopping: list[int] = []

    def stop(signum, frame):  # the signal handler only signals; the loop below waits
        stopping.append(signum)
        _signal_group(server.pid, signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    deadline = float("inf")
    while server.poll() is None:
        if stopping and deadline == float("inf"):
            deadline = time.monotonic() + 10.0
        if time.monotonic() > deadline:  # it did not stop on SIGTERM
            _signal_group(server.pid, signal.SIGKILL)
        time.sleep(0.2)
    _signal_group(server.pid, signal.SIGKILL)  # workers that outlived the server
    return 0 if stopping else server.returncode


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


def _dry_run(cfg: CollectConfig | EvaluateConfig) -> None:
    from .jobs.collect import dry_run as collection_dry_run
    from .jobs.evaluate import dry_run as evaluation_dry_run

    say((evaluation_dry_run if isinstance(cfg, EvaluateConfig) else collection_dry_run)(cfg))


@dataclass(frozen=True)
class Job:
    config: type
    run: Callable
    dry_run: bool = False  # takes --dry-run (an MLLM agent's cost, nothing sent)
    retry_dropped: bool = False  # takes --retry-dropped (run the tasks the planner dropped again)
    folder: Callable = attrgetter("output_dir")  # the folder whose logs/ gets the job's log file


JOBS = {
    "build-memory": Job(BuildMemoryConfig, _build_memory, retry_dropped=True),
    "collect-preferences": Job(CollectConfig, _collect_preferences, dry_run=True),
    "pretrain-retriever": Job(PretrainConfig, _pretrain_retriever),
    "pretrain-scene-encoder": Job(SceneEncoderConfig, _pretrain_scene_encoder, folder=attrgetter("run_root")),
    "index-memory": Job(IndexMemoryConfig, _index_memory, folder=attrgetter("memory_dir")),
    "train-retriever": Job(TrainRetrieverConfig, _train_retriever),
    "sweep-retriever": Job(SweepConfig, _sweep_retriever),
    "reference-effect": Job(ReferenceEffectConfig, _reference_effect, folder=_reference_effect_folder),
    "evaluate": Job(EvaluateConfig, _evaluate, dry_run=True),
}


def plain(doc: str | None) -> str:
    """A docstring as help text: dedented, without reStructuredText markup."""
    return inspect.cleandoc(doc or "").replace("``", "").replace(":class:", "").replace("`", "")


def summary(doc: str | None) -> str:
    """The first sentence of a job config's docstring, without its 'Job <name>:' prefix."""
    first = " ".join(plain(doc).split("\n\n")[0].split())
    first = re.sub(r"^Job [\w-]+: ", "", first)
    return first.split(". ")[0].rstrip(".")


VERBOSE = "show Ray's, Ray Train's and the libraries' logs here too (they always go to <output_dir>/logs/)"


def log_folder(command: str, cfg) -> Path:
    """The folder whose logs/ gets the command's log file (the pipeline's: its output_dir)."""
    return Path(JOBS[command].folder(cfg) if command in JOBS else cfg.output_dir)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .jobs.pipeline import PipelineConfig

    parser = argparse.ArgumentParser(  # no abbreviated flags: an override that starts like one is an error, not a flag
        prog="mart", description=plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False
    )
    parser.add_argument("--version", action="version", version=f"mart-dist {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="<command>")
    overrides = {
        "nargs": "*",
        "metavar": "key=value",
        "help": "override a config field (dotted path, YAML value), e.g. plan.repeats=2",
    }
    for name, job in JOBS.items():
        p = sub.add_parser(
            name,
            allow_abbrev=False,
            help=summary(job.config.__doc__),
            description=plain(job.config.__doc__),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        p.add_argument("--config", required=True, type=Path, help=f"the job's YAML config (jobs/{name.replace('-', '_')}.yaml)")
        p.add_argument("overrides", **overrides)
        p.add_argument("--verbose", action="store_true", help=VERBOSE)
        if job.dry_run:
            p.add_argument(
                "--dry-run", action="store_true", help="print the MLLM requests, images and tokens it would need; send nothing"
            )
        if job.retry_dropped:
            p.add_argument(
                "--retry-dropped",
                action="store_true",
                help="run the tasks the planner dropped again (a resume keeps them dropped)",
            )
    p = sub.add_parser(
        "pipeline",
        allow_abbrev=False,
        help="every stage: memory, collection, training, evaluation (skips what is done)",
        description=plain(PipelineConfig.__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--config", type=Path, help="the pipeline's YAML config (default jobs/pipeline.yaml)")
    which.add_argument("--preset", help="jobs/pipeline_<preset>.yaml, e.g. smoke")
    p.add_argument("--fresh", action="store_true", help="delete the output folder (one this pipeline made) and start over")
    p.add_argument("--verbose", action="store_true", help=VERBOSE)
    p.add_argument("overrides", **{**overrides, "help": "override a field of the pipeline's config, e.g. collect.plan.repeats=2"})
    p = sub.add_parser("ui", help="the MLflow UI of a run folder, on the runs", description=plain(ui.__doc__))
    p.add_argument(
        "--root", type=Path, default=Path("runs/pipeline"), help="the run folder holding mlflow.db (default runs/pipeline)"
    )
    p.add_argument("--port", type=int, default=5000, help="port (default 5000)")
    p.add_argument("--workers", type=int, default=1, help="the server's uvicorn workers (default 1)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    p = sub.add_parser(
        "config",
        help="every field of a job's config: type, default and meaning",
        description="Print the configuration reference of a job (generated from its pydantic model).",
    )
    p.add_argument("job", choices=[*JOBS, "pipeline", "all"], help="a job, or all (docs/configuration.md, in Markdown)")
    p.add_argument("--markdown", action="store_true", help="as the Markdown table docs/configuration.md holds")
    p = sub.add_parser(
        "report",
        help="the current results page (docs/results.md) from finished runs",
        description=plain(report_command.__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("runs", nargs="+", type=Path, help="finished pipelines' output_dirs (or evaluate output_dirs)")
    p.add_argument("--out", type=Path, default=Path("docs/results.md"), help="the page (default docs/results.md)")
    p.add_argument("--readme", type=Path, default=None, help="also put the summary table in this file's results block")
    p = sub.add_parser(
        "cache",
        help="the shared caches: list, verify or remove their entries",
        description=plain(cache_command.__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("action", choices=["list", "verify", "remove"])
    p.add_argument("paths", nargs="*", type=Path, help="cache roots (list, verify; default runs/) or entries (remove)")
    return parser


def report_command(runs: list[Path], out: Path, readme: Path | None, argv: list[str]) -> int:
    """The current results as one page (docs/results.md) and its figure, from finished runs'
    results.json; with --readme, the summary table in that file's results block too.

      mart report runs/pipeline runs/pipeline_seed1 --readme README.md
    """
    from .jobs.report import write_report

    try:
        page = write_report(runs, out, readme, argv[1:])
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"results: {page}" + (f"; the table in {readme}" if readme else ""))
    return 0


def cache_command(action: str, paths: list[Path]) -> int:
    """The caches that pipelines share (scene encoders, distractor homes, interaction, pretrained
    scorers): every entry is a folder with an ENTRY.json written last.

      mart cache list [ROOT ...]       the entries under each root (default runs/), and builds in progress
      mart cache verify [ROOT ...]     check every entry's files against its marker (exit 1: a corrupt one)
      mart cache remove ENTRY ...      take entries out (under their lock); the next job that needs one rebuilds it
    """
    from . import cache

    if action == "remove":
        if not paths:
            raise InputError("mart cache remove: name the entries to remove (folders holding ENTRY.json)")
        for path in paths:
            if not (path / cache.MARKER).exists() and not path.is_dir():
                raise InputError(f"{path}: not a cache entry (no {cache.MARKER})")
            cache.remove(path, say)
        return 0
    bad = 0
    for root in paths or [Path("runs")]:
        if not root.is_dir():
            raise InputError(f"{root}: no such folder")
        for path, marker in cache.entries(root):
            if action == "verify":
                try:
                    cache.check(path)
                except cache.CacheCorrupt as e:
                    bad += 1
                    say(f"CORRUPT {e}")
                    continue
            size = sum(marker["files"].values()) / 2**20
            built = marker["built_by"]["command"]
            say(f"{path}  {marker['what']}, {len(marker['files'])} files, {size:.1f} MiB, built by {built}")
        for owner in sorted(root.rglob(f"{cache.LOCKS}/*.owner.json")):
            say(f"building: {owner.parent.parent / owner.name.removesuffix('.owner.json')}: {cache.describe_owner(owner)}")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    from .jobs.pipeline import PipelineConfig

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse printed a usage error (2: e.g. an override that looks like a flag) or --help (0)
        return int(e.code or 0)
    if args.command == "ui":
        return ui(args.root, args.port, args.host, args.workers)
    if args.command == "cache":
        try:
            return cache_command(args.action, args.paths)
        except (InputError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.command == "config":
        from .config_reference import document, reference

        configs = {"pipeline": PipelineConfig, **{name: job.config for name, job in JOBS.items()}}
        text = document(configs) if args.job == "all" else reference(args.job, configs[args.job], markdown=args.markdown)
        try:
            print(text, flush=True)
        except BrokenPipeError:  # `mart config pipeline | head`
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    given = argv if argv is not None else sys.argv[1:]  # cited by what a run records
    if args.command == "report":
        return report_command(args.runs, args.out, args.readme, given)
    if args.command == "pipeline":
        cls, run = PipelineConfig, lambda cfg: _pipeline(cfg, shlex.join(["mart", *given]))
        path = args.config or Path(f"jobs/pipeline_{args.preset}.yaml" if args.preset else "jobs/pipeline.yaml")
    else:
        job = JOBS[args.command]
        cls, run, path = job.config, _dry_run if getattr(args, "dry_run", False) else job.run, args.config
        if getattr(args, "retry_dropped", False):
            run = partial(job.run, retry_dropped=True)
    # errors by kind (mart_dist.errors): bad config or input data -> 2; a job that failed -> 1 with
    # its message; anything else is a bug and leaves with its traceback (exit 1)
    try:
        cfg = load_config(path, cls, args.overrides)
        if getattr(args, "fresh", False):
            from .jobs.pipeline import remove_output

            remove_output(cfg.output_dir)  # before the log file opens there
        log_file = log_folder(args.command, cfg) / "logs" / f"{args.command}.log"
        tags = {"mart.overrides": " ".join(args.overrides)} if args.overrides else {}
        with run_context(tags=tags), quiet(log_file, args.verbose):
            if not args.verbose:
                say(f"logs: {log_file} (--verbose shows them here)")
            run(cfg)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except JobFailed as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
