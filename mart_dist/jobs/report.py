"""Current results as one page: ``mart report RUN [RUN ...]`` writes ``docs/results.md`` and its
figure from finished runs' ``results.json`` (a pipeline's ``output_dir``, or an evaluate job's).

The page opens with the summary table (one row per run and memory protocol: the baselines,
stage 1, MART, MART's paired difference with stage 1, the Oracle), then gives each run its config
summary, the command that made it, and its full tables: every method's SR / SR-Sub / AS / AS-Sub
with 95% task-bootstrap intervals, MART's paired differences, and stage 1's retrieval quality
(top-1 same home, recall@8). With ``--readme`` the summary table also replaces the block between
``<!-- results:begin -->`` and ``<!-- results:end -->`` of that file, so the front page shows the
same numbers and nobody retypes them.
"""

from __future__ import annotations

import json
import os
import re
import shlex
from dataclasses import dataclass
from datetime import date
from pathlib import Path

from ..errors import InputError

SUMMARY_METHODS = ["PA", "RAP", "Scene encoder", "MART", "Oracle"]
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
METHODS_LEGEND = (
    "Methods: **PA**, the agent with no reference; **LP** and **SL**, the paper's LLaVA-Plain and similarity + LLaVA "
    "baselines, judged here by what the column names (the shipped scorer's MiniLM text tower, zero-shot, in LLaVA's "
    "place); **RAP**, MiniLM text plus colour-histogram image similarity; **Scene encoder**, stage 1's top-1; "
    "**Scene encoder + RAP**, stage 1's top 8 re-ranked by RAP; **MART**, stage 1's top 8 re-ranked by the "
    "Bradley-Terry scorer trained on rollouts, with its ablations (one-stage over the whole memory, +Abstain, "
    "Sim+FTM, w/o Abstraction); **Oracle**, the candidate with the best SR in a noisy probe (so it can sit below "
    "RAP). Seed: the benchmark generator's (homes, tasks, start poses).\n"
)


@dataclass
class RunResults:
    folder: Path
    results: dict  # results.json
    config: dict  # the pipeline's (or the evaluate job's) config, as recorded with the run
    command: str | None  # the command that made it, where the run recorded one

    lm_base: str | None = None  # what LP and SL judged with, where not LLaVA (evaluate's method_labels.json)

    @property
    def label(self) -> str:
        bench = _benchmark(self.config)
        if not bench:
            return self.folder.name
        homes = "coloured" if bench.get("room_colours") else "grey"
        tasks = next(iter(self.results.get("novel_task", self.results.get("with_own", {})).values()), {}).get("n_tasks")
        return f"{homes} homes, seed {bench.get('seed', 0)}, {tasks} test tasks"


def _benchmark(config: dict) -> dict:
    """The benchmark section of a pipeline's config (build_memory's) or a job's own."""
    return config.get("build_memory", config).get("benchmark", {})


def load_run(folder: Path) -> RunResults:
    """A finished run: ``<folder>/evaluation/results.json`` (a pipeline) or ``<folder>/results.json``."""
    from .evaluate import LABELS_FILE

    folder = Path(folder)
    for results, marker in ((folder / "evaluation" / "results.json", folder / "pipeline.json"), (folder / "results.json", None)):
        if results.exists():
            try:
                data = json.loads(results.read_text())
                recorded = json.loads(marker.read_text()) if marker is not None and marker.exists() else {}
            except json.JSONDecodeError as e:
                raise InputError(f"{results}: not JSON ({e})") from None
            if not any(p in data for p in ("with_own", "novel_task")):
                raise InputError(f"{results}: no protocol table (with_own or novel_task): not an evaluation's results.json")
            labels = results.with_name(LABELS_FILE)  # written beside results.json since it exists
            base = json.loads(labels.read_text()).get("lm_base") if labels.exists() else None
            return RunResults(folder, data, recorded.get("config", {}), recorded.get("command"), base)
    raise InputError(f"{folder}: no results.json (evaluation/results.json of a pipeline, or results.json of mart evaluate)")


def summary_table(runs: list[RunResults]) -> str:
    """One row per run and protocol: SR of the summary methods and MART - Scene encoder [95%]."""
    head = ["run, protocol", "tasks", *SUMMARY_METHODS, "MART - Scene encoder [95%]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run in runs:
        for protocol in ("novel_task", "with_own"):
            by_m = run.results.get(protocol)
            if not by_m:
                continue
            tasks = next(iter(by_m.values()))["n_tasks"]
            cells = [f"{by_m[m]['sr']:.3f}" if m in by_m else "-" for m in SUMMARY_METHODS]
            d = run.results.get("differences", {}).get(protocol, {}).get("MART-Scene encoder")
            diff = f"{d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" if d else "-"
            lines.append(f"| {run.label}, {protocol} | {tasks} | " + " | ".join(cells) + f" | {diff} |")
    return "\n".join(lines)


def run_section(run: RunResults) -> str:
    from .evaluate import format_quality, format_results

    cfg = run.config
    lines = [f"## {run.label}", ""]
    # the command without its output folder (where a developer's run went is no reader's business)
    command = " ".join(t for t in (run.command or "").split() if not t.startswith("output_dir="))
    lines.append(f"- made by: `{command}`" if command else "- made by: (the run recorded no command)")
    if cfg:
        bench = _benchmark(cfg)
        shown = {}
        shown.update({f"benchmark.{k}": bench[k] for k in ("seed", "train_scenes", "test_scenes", "room_colours") if k in bench})
        lines.append("- config (recorded with the run, `pipeline.json`): " + ", ".join(f"`{k}={v}`" for k, v in shown.items()))
    for protocol in ("with_own", "novel_task"):
        if protocol in run.results:
            lines += [
                "",
                f"### {protocol}",
                "",
                format_results(run.results[protocol], run.results.get("differences", {}).get(protocol), run.lm_base),
            ]
            lines.append(format_quality(run.results.get("retrieval", {}).get(protocol, {}), run.lm_base))
    return "\n".join(lines)


def page(runs: list[RunResults], command: str, figure: str) -> str:
    intro = (
        "# Current results\n\n"
        f"Written by `mart report` on {date.today().isoformat()} from the `results.json` of {len(runs)} runs (each "
        "run's command is below; `mart report RUN... --readme README.md` regenerates this page, its figure and the "
        "README's table). SR is over unseen test tasks x repeats of the embedded scripted explorer following the "
        "reference it is handed. `with_own`: the test memory holds the task's own trajectory (the paper's "
        "protocol); `novel_task`: it does not. Intervals are 95% task bootstraps; differences are paired by task.\n\n"
        + METHODS_LEGEND
    )
    return "\n".join([intro, summary_table(runs), "", f"![SR by method and run]({figure})", "", *map(run_section, runs)]) + "\n"


def plot(runs: list[RunResults], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    protocols = [p for p in ("novel_task", "with_own") if any(p in r.results for r in runs)]
    fig, axes = plt.subplots(1, len(protocols), figsize=(6.5 * len(protocols), 0.5 + 0.9 * len(runs) + 1.5), squeeze=False)
    width = 0.8 / len(SUMMARY_METHODS)
    for ax, protocol in zip(axes[0], protocols):
        for i, m in enumerate(SUMMARY_METHODS):
            rows = [r.results.get(protocol, {}).get(m) for r in runs]
            sr = np.array([row["sr"] if row else np.nan for row in rows])
            err = np.array([[row["sr"] - row["sr_lo"], row["sr_hi"] - row["sr"]] if row else [0, 0] for row in rows]).T
            ax.barh(np.arange(len(runs)) + i * width, sr, width, xerr=err, capsize=2, label=m)
        ax.set_yticks(np.arange(len(runs)) + 0.4 - width / 2, [r.folder.name for r in runs], fontsize=8)
        ax.invert_yaxis()
        ax.set(xlim=(0, 1), xlabel="SR (95% task bootstrap)", title=f"unseen tasks, {protocol}")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def replace_block(text: str, table: str, where: Path) -> str:
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise InputError(f"{where}: needs one {BEGIN} ... {END} block for the results table")
    return re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _: f"{BEGIN}\n{table}\n{END}", text, flags=re.S)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(folders: list[Path], out: Path, readme: Path | None = None, argv: list[str] | None = None) -> Path:
    """The page, its figure (beside it, ``images/results_sr.png``) and, with ``readme``, its table there."""
    runs = [load_run(f) for f in folders]
    command = shlex.join(["mart", "report", *(argv if argv is not None else map(str, folders))])
    figure = out.parent / "images" / "results_sr.png"
    plot(runs, figure)
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, page(runs, command, os.path.relpath(figure, out.parent)))
    if readme is not None:
        _atomic_write(readme, replace_block(readme.read_text(), summary_table(runs), readme))
    return out
