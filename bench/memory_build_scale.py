"""Build-memory at scale on this machine: tasks/s by actor count, the driver's peak RSS, bytes on disk.

  1. tasks/s with 2 actors vs 1 actor, the same tasks            (goal >= 1.8x on 2 cores)
  2. the driver's peak RSS at each task count, and its course      (goal < 1 GB, not growing with the tasks)
  3. bytes per trajectory of memory/train.parquet                 (no goal: what 10^5 tasks cost on disk)

Each run is ``mart build-memory --config CONFIG`` in a subprocess on a fresh output folder, with
``benchmark.train_scenes`` set to tasks / tasks_per_scene; its RSS (the driver only: Ray's own
processes and the actors are other processes) is sampled every 0.2 s. tasks/s is the train
split's tasks over the split's time: from its plan written (``expert/train/plan.json``, before
the actors start) to its memory table written (after the merge), so Ray's start and the test
split are left out; the job's whole wall time is printed beside it.

Usage: python bench/memory_build_scale.py [--config jobs/build_memory_100k.yaml] [--tasks 1000,8000] [--actors 1,2]
                                         [--out DIR] [--plot PNG]
``--out`` keeps the builds in DIR/<tasks>x<actors> (else a temporary folder): a rerun resumes an
interrupted build there, and then only its RSS and bytes mean anything, not its tasks/s. Each
build's RSS samples are appended to DIR/<tasks>x<actors>/driver_rss.tsv as they are taken.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import yaml


def _sample_rss(proc: subprocess.Popen, peak: list[int], trace: list[tuple[float, int]], log: Path) -> None:
    """The driver's peak RSS, and a sample every 5 s (its course over the build) into ``trace``
    and, as it goes, onto ``log`` (unix time, RSS bytes): a build cut short keeps its course."""
    p, start = psutil.Process(proc.pid), time.perf_counter()
    with log.open("a") as f:
        while proc.poll() is None:
            try:
                rss = p.memory_info().rss
            except psutil.NoSuchProcess:
                return
            peak[0] = max(peak[0], rss)
            if not trace or time.perf_counter() - start - trace[-1][0] >= 5:
                trace.append((time.perf_counter() - start, rss))
                f.write(f"{time.time():.0f}\t{rss}\n")
                f.flush()
            time.sleep(0.2)


def build(config: Path, tasks: int, actors: int, root: Path) -> dict:
    """One build of ``tasks`` train tasks on ``actors`` actors: its wall time, peak driver RSS, disk."""
    per_scene = yaml.safe_load(config.read_text())["benchmark"].get("tasks_per_scene", 4)
    out = root / f"{tasks}x{actors}"
    argv = [sys.executable, "-m", "mart_dist", "build-memory", "--config", str(config), f"output_dir={out}"]
    argv += [f"benchmark.train_scenes={-(-tasks // per_scene)}", f"ray.num_actors={actors}"]
    start, peak, trace = time.perf_counter(), [0], []
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    out.mkdir(parents=True, exist_ok=True)
    sampler = threading.Thread(target=_sample_rss, args=(proc, peak, trace, out / "driver_rss.tsv"), daemon=True)
    sampler.start()
    _, err = proc.communicate()
    seconds = time.perf_counter() - start
    sampler.join()
    if proc.returncode:
        raise SystemExit(f"build-memory failed ({proc.returncode}):\n{err[-3000:]}")
    table = out / "memory" / "train.parquet"
    rows = pq.ParquetFile(table).metadata.num_rows
    split_s = table.stat().st_mtime - (out / "expert" / "train" / "plan.json").stat().st_mtime
    size = table.stat().st_size
    return {
        **{"tasks": tasks, "actors": actors, "seconds": split_s, "wall": seconds, "rows": rows},
        **{"rss": peak[0], "trace": trace, "bytes": size},
    }


def plot(runs: list[dict], path: Path) -> None:
    """The driver's RSS over each build's wall time: flat lines are the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in runs:
        t, rss = zip(*r["trace"]) if r["trace"] else ((), ())
        ax.plot([x / 60 for x in t], [x / 2**20 for x in rss], label=f"{r['tasks']:,} tasks, {r['actors']} actor(s)")
    ax.axhline(1024, color="grey", linestyle="--", linewidth=1, label="goal: 1 GB")
    ax.set(xlabel="minutes since the job started", ylabel="driver RSS (MB)", title="mart build-memory: driver memory")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", type=Path, default=Path("jobs/build_memory_100k.yaml"))
    ap.add_argument("--tasks", default="1000,8000")
    ap.add_argument("--actors", default="1,2")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None, help="a PNG of each build's driver RSS over time")
    args = ap.parse_args()
    sizes, actors = [int(x) for x in args.tasks.split(",")], [int(x) for x in args.actors.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as d:
        d = args.out or d
        for n in sizes:
            for a in actors if n == sizes[0] else actors[-1:]:  # the ratio on the smallest size only
                runs.append(build(args.config, n, a, Path(d)))
                r = runs[-1]
                print(
                    f"{r['tasks']:>7} tasks, {r['actors']} actor(s): {r['seconds']:7.1f} s, "
                    f"{r['tasks'] / r['seconds']:5.2f} tasks/s (job {r['wall']:.0f} s), "
                    f"peak driver RSS {r['rss'] / 2**20:6.0f} MB, {r['bytes'] / r['rows']:7.0f} B/trajectory ({r['rows']} rows)",
                    flush=True,
                )
                course = [r["trace"][int(q * (len(r["trace"]) - 1))][1] / 2**20 for q in (0.1, 0.5, 0.9)] if r["trace"] else []
                print("    driver RSS at 10% / 50% / 90% of the job: " + " / ".join(f"{x:.0f}" for x in course) + " MB")
    one = [r for r in runs if r["actors"] == actors[0] and r["tasks"] == sizes[0]]
    two = [r for r in runs if r["actors"] == actors[-1] and r["tasks"] == sizes[0]]
    if len(actors) > 1 and one and two:
        ratio = one[0]["seconds"] / two[0]["seconds"]
        verdict = "OK" if ratio >= 1.8 else "MISSED"
        print(f"{actors[-1]} actors / {actors[0]} actor = {ratio:.2f}x tasks/s  (goal >= 1.8x) {verdict}")
    if args.plot:
        plot(runs, args.plot)
    peak = max(r["rss"] for r in runs) / 2**30
    print(f"peak driver RSS {peak:.2f} GB  (goal < 1 GB) {'OK' if peak < 1 else 'MISSED'}")


if __name__ == "__main__":
    main()
