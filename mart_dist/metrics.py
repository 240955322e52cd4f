"""The paper's metrics (section 4.1) and task-level bootstrap intervals.

Per episode of a task with n sub-tasks and per-sub-task step limit H:

* SR      = 1 if every sub-task was completed, else 0;
* SR-Sub  = completed sub-tasks / n;
* AS      = steps taken if the task succeeded, else the limit n * H;
* AS-Sub  = mean over the n sub-tasks of (steps spent on it if completed, else H) — a sub-task
  never reached (an earlier one failed) also counts at the limit.

A method's figure is the mean over tasks of its per-task means (every task weighs the same,
also when infrastructure errors removed some of its episodes); the 95% interval resamples
tasks. Infrastructure errors are excluded, never counted as failures.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from .records import EpisodeRecord

METRICS = ("sr", "sr_sub", "as", "as_sub")


def episode_metrics(row: EpisodeRecord, horizon: int) -> dict[str, float]:
    done, n = list(row.subtask_successes), row.n_subtasks
    per_sub = row.subtask_steps
    as_sub = float("nan")
    if per_sub is not None:
        spent = [per_sub[k] if k < len(per_sub) and done[k] else horizon for k in range(n)]
        as_sub = float(np.mean(spent))
    return {"sr": float(row.success), "sr_sub": sum(done) / n, "as": float(row.steps_or_limit(horizon)), "as_sub": as_sub}


def bootstrap_mean(values, resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean and 95% bootstrap interval of ``values`` (one value per task)."""
    v = np.asarray(list(values), dtype=float)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    means = v[np.random.default_rng(seed).integers(0, v.size, size=(resamples, v.size))].mean(axis=1)
    return float(v.mean()), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def per_task(rows: list[EpisodeRecord], horizon: int) -> dict[str, dict[str, float]]:
    """Task id -> mean of each metric over the task's valid episodes."""
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        if r.valid:
            by_task[r.task_id].append(episode_metrics(r, horizon))
    return {t: {m: float(np.mean([e[m] for e in eps])) for m in METRICS} for t, eps in sorted(by_task.items())}


def summarise(rows: list[EpisodeRecord], horizon: int) -> dict[str, float]:
    """``{sr, sr_lo, sr_hi, sr_sub, ..., n_tasks, n_episodes, infra_errors}`` for one method."""
    tasks = per_task(rows, horizon)
    out: dict[str, float] = {}
    for m in METRICS:
        out[m], out[f"{m}_lo"], out[f"{m}_hi"] = bootstrap_mean(t[m] for t in tasks.values())
    out["n_tasks"] = len(tasks)
    out["n_episodes"] = sum(r.valid for r in rows)
    out["infra_errors"] = sum(not r.valid for r in rows)
    return out


def paired_difference(a, b, resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over tasks (a[i], b[i]: two methods on task i, same start seeds) and its 95%
    interval from resampling tasks, both methods together."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return bootstrap_mean(d, resamples, seed)
