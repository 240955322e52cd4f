"""N pipelines one after the other, then N at once, each on cold shared caches: wall times, exit
codes, how often each cache entry was built, and whether every results.json is the same.

    python bench/concurrent_pipelines.py runs/bench_concurrent --n 3

The config is the smoke preset plus an interaction pretraining on 6 generated homes (the caches a
seed sweep shares: the scene encoder, the interaction, the pretrained scorer); ``--config`` takes
another pipeline config. ``OUT/seq/`` and ``OUT/par/`` each get N run folders and their caches.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def interaction_smoke(homes: int) -> dict:
    """The smoke preset with a small ``labels: interaction`` pretraining (its model the train section's)."""
    cfg = yaml.safe_load((REPO / "jobs" / "pipeline_smoke.yaml").read_text())
    cfg["pretrain"] = {
        "labels": "interaction",
        "benchmark": {"train_scenes": homes, "tasks_per_scene": 3},
        "model": {**cfg["train"]["model"], "lora": {"enabled": False}},
        "optim": {"epochs": 1, "tasks_per_batch": 2, "val_fraction": 0.34},
        "distributed": {"num_workers": 2, "cpus_per_worker": 0.5},
    }
    return cfg


def run(cfg: dict, root: Path, n: int, at_once: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")}
    t0, jobs = time.monotonic(), {}
    for i in range(n):
        path = root / f"P{i}.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump({**cfg, "output_dir": str(root / f"P{i}")}))
        argv = [sys.executable, "-m", "mart_dist", "pipeline", "--config", str(path)]
        jobs[i] = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if at_once:
            time.sleep(1)
        else:
            jobs[i].communicate()
    outs = {i: job.communicate() for i, job in jobs.items()}
    wall = time.monotonic() - t0
    logs = [(root / f"P{i}" / "logs" / "pipeline.log").read_text() for i in range(n)]
    results = [_results(root / f"P{i}") for i in range(n)]
    return {
        "wall_s": round(wall, 1),
        "exit_codes": [jobs[i].returncode for i in range(n)],
        "entries": len(list(root.rglob("ENTRY.json"))),
        "built": {
            "scene encoder": sum(log.count("copied into the cache") + log.count(": trained now") for log in logs),
            "interaction": sum(log.count("interaction [collect] running") for log in logs),
            "pretrained scorer": sum(log.count("pretrained scorer: training on") for log in logs),
        },
        "waiting_lines": sum(out.count("cache: waiting for") for out, _ in outs.values()),
        "results_equal": all(r == results[0] for r in results) and results[0] is not None,
        "results": results[0],
    }


def _results(folder: Path) -> dict | None:
    path = folder / "evaluation" / "results.json"
    return json.loads(path.read_text()) if path.exists() else None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="a new folder for the runs and their caches")
    p.add_argument("--n", type=int, default=3, help="pipelines (default 3)")
    p.add_argument("--homes", type=int, default=6, help="generated homes of the interaction pretraining (default 6)")
    p.add_argument("--config", type=Path, help="another pipeline config (its output_dir is replaced)")
    a = p.parse_args()
    if a.out.exists() and any(a.out.iterdir()):
        print(f"error: {a.out}: not empty (the bench needs cold caches)", file=sys.stderr)
        return 2
    cfg = yaml.safe_load(a.config.read_text()) if a.config else interaction_smoke(a.homes)
    report = {"one after the other": run(cfg, a.out / "seq", a.n, False), "at once": run(cfg, a.out / "par", a.n, True)}
    seq, par = report["one after the other"], report["at once"]
    print(f"{'':22}{'wall s':>8}  exit codes  entries  built (encoder, interaction, scorer)  waits  results equal")
    for name, r in report.items():
        built = ", ".join(str(v) for v in r["built"].values())
        codes, waits = str(r["exit_codes"]), r["waiting_lines"]
        print(f"{name:22}{r['wall_s']:8.1f}  {codes:10}  {r['entries']:7}  {built:37}  {waits:5}  {r['results_equal']}")
    same = seq["results"] == par["results"]
    print(f"at once / one after the other: {par['wall_s'] / seq['wall_s']:.2f}x; results.json the same across both: {same}")
    (a.out / "report.json").write_text(json.dumps({k: {**v, "results": None} for k, v in report.items()}, indent=2))
    return 0 if same and seq["results_equal"] and par["results_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
