"""Retrieval quality without rollouts: does a ranking put a trajectory of the query's home first?

top1_same_scene: the share of queries whose top-1 trajectory comes from the query's scene;
recall_at_k: the share with at least one same-scene trajectory among the top k. Queries whose
candidates hold no same-scene trajectory are left out (nothing to find). An abstention (a None
at rank 0) counts as a miss at rank 1 and is skipped for recall.
"""

from __future__ import annotations

import numpy as np


def same_scene_quality(rankings: dict, scene_of_task: dict[str, str], scene_of_traj: dict[str, str], k: int = 8) -> dict:
    """``rankings``: (task_id, repeat) -> [(traj_id | None, score), ...], best first."""
    top1, recall = [], []
    for (task_id, _), ranking in rankings.items():
        scene = scene_of_task[task_id]
        ids = [i for i, _ in ranking]
        if not any(scene_of_traj.get(i) == scene for i in ids if i is not None):
            continue
        top1.append(bool(ids) and ids[0] is not None and scene_of_traj[ids[0]] == scene)
        recall.append(any(scene_of_traj[i] == scene for i in [i for i in ids if i is not None][:k]))
    return {
        "top1_same_scene": float(np.mean(top1)) if top1 else float("nan"),
        f"recall_at_{k}": float(np.mean(recall)) if recall else float("nan"),
        "n_queries": len(top1),
    }


def sibling_entered(query, memory) -> bool:
    """Whether another trajectory of the query's home shows the room its start panorama shows
    (generator facts in the steps' meta; for splitting a measurement, never for ranking)."""
    from .stage1.encoder import image_indices, step_room

    start = step_room(query, 0)
    sibs = (t for t in memory if t.scene_id == query.scene_id and t is not query)
    return any(start in {step_room(t, i) for i in image_indices(t, "all")} for t in sibs)
