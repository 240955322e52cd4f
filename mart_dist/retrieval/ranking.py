"""A ranking: (traj_id, score) pairs, best first; ties break by traj_id so it is deterministic."""

from __future__ import annotations

Ranking = list[tuple[str, float]]


def ranked(ids: list[str], scores) -> Ranking:
    pairs = [(i, float(s)) for i, s in zip(ids, scores)]
    return sorted(pairs, key=lambda p: (-p[1], p[0]))
