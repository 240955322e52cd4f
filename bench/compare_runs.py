"""Two or more finished pipelines side by side: every method's SR on both memory protocols, and
each later run's SR minus the first's, paired by task (the same benchmark seed gives the same
tasks; a paired task bootstrap, 95%). Run by hand:

    python bench/compare_runs.py runs/pipeline runs/pipeline_new   # a baseline run, then another
    python bench/compare_runs.py runs/pipeline runs/pipeline_grey --unpaired   # different benchmarks

Prints a markdown table (and writes it to ``<last run>/evaluation/compare.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scene_encoder_levers import sr_by_task  # noqa: E402


def table(runs: list[Path], paired: bool) -> str:
    from mart_dist.metrics import paired_difference

    results = [json.loads((r / "evaluation" / "results.json").read_text()) for r in runs]
    protocols = [p for p in ("novel_task", "with_own") if all(p in r for r in results)]
    methods = [m for m in results[0][protocols[0]] if all(m in r[protocols[0]] for r in results)]
    head = " | ".join(r.name for r in runs)
    diffs = " | ".join(f"{r.name} - {runs[0].name} [95%]" for r in runs[1:]) if paired else ""
    lines = [f"| protocol | method | {head}{' | ' + diffs if diffs else ''} |"]
    lines.append("|" + "---|" * (2 + len(runs) + (len(runs) - 1 if paired else 0)))
    for protocol in protocols:
        for method in methods:
            cells = [f"{r[protocol][method]['sr']:.3f}" for r in results]
            if paired:
                base = sr_by_task(runs[0] / "evaluation", protocol, method)
                for run in runs[1:]:
                    other = sr_by_task(run / "evaluation", protocol, method)
                    common = sorted(set(base) & set(other))  # none for PA: it retrieves nothing
                    d = paired_difference([other[t] for t in common], [base[t] for t in common]) if common else None
                    cells.append(f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]" if d else "-")
            lines.append(f"| {protocol} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--unpaired", action="store_true", help="runs on different benchmarks: no paired differences")
    args = p.parse_args()
    from inputs import a_pipeline

    for run in args.runs:
        a_pipeline(run)
    out = table(args.runs, not args.unpaired)
    print(out)
    (args.runs[-1] / "evaluation" / "compare.md").write_text(out + "\n")


if __name__ == "__main__":
    main()
