"""Success rates per (task, reference) and the Bradley-Terry preference pairs (paper 3.3).

For task t and reference j with valid (non-infra) episodes n_tj and successes s_tj,
``SR_tj = s_tj / n_tj``. Every unordered pair of t's references {i, j} with SR_ti != SR_tj
gives one pair (chosen = the higher SR, rejected = the lower, margin = SR_chosen - SR_rejected):
at most C(K, 2) per task, ties dropped. Infra errors are counted but never enter a rate; the
no-reference rows (reference_id null) give the plain agent's rate and no pairs.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from itertools import combinations
from typing import Any

from .records import EpisodeRecord


def sr_table(episodes: Iterable[EpisodeRecord]) -> list[dict[str, Any]]:
    acc: dict[tuple[str, str | None], list[int]] = defaultdict(lambda: [0, 0, 0])
    for e in episodes:
        a = acc[(e.task_id, e.reference_id)]
        if e.valid:
            a[0] += 1
            a[1] += bool(e.success)
        else:
            a[2] += 1
    rows = []
    for (task_id, ref), (n, s, infra) in sorted(acc.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
        rows.append(
            {
                "task_id": task_id,
                "reference_id": ref,
                "episodes": n,
                "successes": s,
                "infra_errors": infra,
                "sr": s / n if n else None,
            }
        )
    return rows


def preference_pairs(sr_rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in sr_rows:
        if r["reference_id"] is not None and r["sr"] is not None:
            by_task[r["task_id"]].append(r)
    pairs = []
    for task_id in sorted(by_task):
        for a, b in combinations(sorted(by_task[task_id], key=lambda r: r["reference_id"]), 2):
            if a["sr"] == b["sr"]:
                continue
            hi, lo = (a, b) if a["sr"] > b["sr"] else (b, a)
            pairs.append(
                {
                    "task_id": task_id,
                    "chosen_id": hi["reference_id"],
                    "rejected_id": lo["reference_id"],
                    "sr_chosen": hi["sr"],
                    "sr_rejected": lo["sr"],
                    "margin": hi["sr"] - lo["sr"],
                }
            )
    return pairs


def sr_spread(sr_rows: Iterable[dict[str, Any]]) -> dict[str, float]:
    """max - min SR over each task's references (0 when they all agree)."""
    by_task: dict[str, list[float]] = defaultdict(list)
    for r in sr_rows:
        if r["reference_id"] is not None and r["sr"] is not None:
            by_task[r["task_id"]].append(r["sr"])
    return {t: max(v) - min(v) for t, v in sorted(by_task.items())}
