"""When to hand the agent no reference: a threshold on stage 1's confidence, calibrated on the
train tasks' measured success rates.

For each calibration task, stage 1 ranks the train memory without the task's own trajectory
(the novel_task case); its top-1 score is the confidence c and its gain is
g = SR(task, top-1) - SR(task, no reference), both measured by the collection. The threshold is
the t that maximises sum_i g_i * [c_i >= t] (abstain below t); t = -inf never abstains. Tasks
whose top-1 was not rolled out are left out.
"""

from __future__ import annotations

import numpy as np

from ..images import decode_png
from ..records import Trajectory


def calibrate_threshold(scores_of, memory: list[Trajectory], sr_rows: list[dict]) -> dict:
    """``scores_of(image, trajectories)`` -> stage 1's scores. Returns the threshold and what it
    was chosen on."""
    sr = {(r["task_id"], r["reference_id"]): r["sr"] for r in sr_rows if r["sr"] is not None}
    conf, gain = [], []
    for traj in memory:
        task = traj.task_id
        if (task, None) not in sr:
            continue
        pool = [t for t in memory if t.task_id != task]
        s = scores_of(decode_png(traj.steps[0].image), pool)
        best = int(np.argmax(s))
        if (task, pool[best].traj_id) in sr:
            conf.append(float(s[best]))
            gain.append(sr[(task, pool[best].traj_id)] - sr[(task, None)])
    if not conf:
        return {"threshold": float("-inf"), "n_tasks": 0, "gain": 0.0, "abstain_rate": 0.0}
    order = np.argsort(conf)
    c, g = np.asarray(conf)[order], np.asarray(gain)[order]
    kept_gain = np.concatenate([[g.sum()], g.sum() - np.cumsum(g)])  # abstain on the first i tasks
    i = int(np.argmax(kept_gain))  # first maximum: the fewest abstentions
    threshold = float("-inf") if i == 0 else float((c[i - 1] + c[i]) / 2) if i < len(c) else float(c[-1]) + 1e-6
    return {"threshold": threshold, "n_tasks": len(c), "gain": float(kept_gain[i] / len(c)), "abstain_rate": i / len(c)}
