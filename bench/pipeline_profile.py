"""Where a pipeline's time goes, per stage and phase, for two or more commits run back to back.

Each commit is checked out into its own git worktree and runs ``mart pipeline`` there from
nothing (its own relative cache folders, as a fresh clone would), one after the other on this
machine, into ``OUT/<commit>``. The table gives each stage's seconds and, where the commit
records them (:mod:`mart_dist.profiling`), its phases: start-up (``ray start``, ``actor
start-up``), rollouts, retrieval, training steps, writing; ``other`` is the stage's time that no
phase holds. A commit from before the phases were recorded shows its stage times only.

Usage: python bench/pipeline_profile.py [--commits df83bc9,HEAD] [--preset smoke | --config jobs/pipeline.yaml]
                                        [--out DIR] [--table-only]
``--table-only`` prints the table of the runs already in OUT.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def worktree(commit: str):
    """A fresh checkout of ``commit`` (its own git worktree, removed after)."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        git = ["git", "-C", str(REPO), "worktree"]
        subprocess.run([*git, "add", "--detach", str(tree), commit], check=True, capture_output=True)
        try:
            yield tree
        finally:
            subprocess.run([*git, "remove", "--force", str(tree)], check=False)


def mart(tree: Path, argv: list[str], what: str) -> float:
    """``mart <argv>`` with ``tree``'s code (from ``tree``); its wall time. A failure ends the bench."""
    env = dict(os.environ, PYTHONPATH=str(tree), RAY_USAGE_STATS_ENABLED="0")
    t0 = time.perf_counter()
    argv = [sys.executable, "-m", "mart_dist", *argv]
    proc = subprocess.run(argv, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode:
        raise SystemExit(f"{what}: mart {argv[3]} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def run(commit: str, args, out: Path) -> float:
    """``mart pipeline`` at ``commit`` into ``out``; its wall time."""
    with worktree(commit) as tree:
        argv = ["pipeline", *(["--preset", args.preset] if args.preset else [])]
        argv += [*(["--config", args.config] if args.config else []), f"output_dir={out}"]
        return mart(tree, argv, commit)


ORDER = ("memory", "encoder", "index", "pretrain", "collect", "train", "round", "evaluate")  # the pipeline's


def stages(out: Path) -> dict[str, dict]:
    """stage -> {"seconds", "phases"} from a finished run's stage markers, in the pipeline's order."""
    marks = {p.stem: json.loads(p.read_text()) for p in (out / "stages").glob("*.json") if not p.stem.endswith(".started")}
    rank = lambda s: (ORDER.index(s.rstrip("0123456789")) if s.rstrip("0123456789") in ORDER else len(ORDER), s)  # noqa: E731
    return {s: {"seconds": marks[s]["seconds"], "phases": marks[s].get("phases")} for s in sorted(marks, key=rank)}


def rows(runs: dict[str, dict[str, dict]]) -> list[tuple[str, list[float | None]]]:
    """(label, seconds per commit): each stage, then its phases and ``other``."""
    labels = list(runs)
    order = list(dict.fromkeys(s for r in runs.values() for s in r))
    out = []
    for stage in order:
        out.append((f"**{stage}**", [runs[c].get(stage, {}).get("seconds") for c in labels]))
        names = list(dict.fromkeys(p for c in labels for p in (runs[c].get(stage, {}).get("phases") or {})))
        for name in names:
            out.append((f"{stage}: {name}", [(runs[c].get(stage, {}).get("phases") or {}).get(name) for c in labels]))
        if names:
            other = []
            for c in labels:
                s = runs[c].get(stage, {})
                top = [v for k, v in (s.get("phases") or {}).items() if "/" not in k]
                other.append(s["seconds"] - sum(top) if s.get("phases") is not None else None)
            out.append((f"{stage}: other", other))
    return out


def table(runs: dict[str, dict[str, dict]], walls: dict[str, float]) -> str:
    labels = list(runs)
    head = "| stage / phase | " + " | ".join(f"{c} s" for c in labels)
    head += f" | {labels[-1]} / {labels[0]} |" if len(labels) > 1 else " |"
    lines = [head, "|" + "---|" * (len(labels) + 1 + (len(labels) > 1))]
    for label, values in rows(runs) + [("**pipeline (wall)**", [walls.get(c) for c in labels])]:
        cells = ["-" if v is None else f"{v:.1f}" for v in values]
        if len(labels) > 1:
            a, b = values[0], values[-1]
            cells.append(f"{b / a:.2f}x" if a and b is not None else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--commits", default="df83bc9,HEAD")
    ap.add_argument("--preset", default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--out", type=Path, default=Path("runs/profile"))
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args()
    if not args.preset and not args.config:
        args.preset = "smoke"
    commits = args.commits.split(",")
    walls: dict[str, float] = {}
    out = args.out.resolve()
    for c in commits:
        if not args.table_only:
            walls[c] = run(c, args, out / c)
            print(f"{c}: {walls[c]:.0f} s", flush=True)
        elif (out / c / "wall.json").exists():
            walls[c] = json.loads((out / c / "wall.json").read_text())["seconds"]
        (out / c).mkdir(parents=True, exist_ok=True)
        (out / c / "wall.json").write_text(json.dumps({"seconds": walls.get(c)}))
    print(table({c: stages(out / c) for c in commits}, walls))
    found = [out / c / "evaluation" / "results.json" for c in commits]
    results = [json.loads(p.read_text()) if p.exists() else None for p in found]
    print(f"results.json identical across {', '.join(commits)}: {all(r == results[0] for r in results)}")
    if all(results):
        shared = set.intersection(*(_methods(r) for r in results))
        same = all(_only(r, shared) == _only(results[0], shared) for r in results)
        other = sorted(set.union(*map(_methods, results)) - shared)
        print(f"  on the {len(shared)} methods every commit has: {same}; not in every one: {other}")


def _methods(results: dict) -> set[str]:
    return {m for p, by_m in results.items() if p not in ("differences", "retrieval") for m in by_m}


def _only(results: dict, methods: set[str]) -> dict:
    """``results`` with only ``methods``: their metrics, retrieval quality and MART-X differences."""
    keep = lambda key: key in methods or ("-" in key and key.split("-", 1)[1] in methods)  # noqa: E731
    return {
        p: {p2: {k: v for k, v in m.items() if keep(k)} for p2, m in by_p.items()}
        if p in ("differences", "retrieval")
        else {k: v for k, v in by_p.items() if keep(k)}
        for p, by_p in results.items()
    }


if __name__ == "__main__":
    main()
