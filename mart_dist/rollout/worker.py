"""The rollout actor: one long-lived simulator and one policy, episodes in, episode rows out.

A simulator that raises or hangs is restarted inside the actor and the episode retried, up to
``faults.max_attempts``; an episode that still fails is returned as ``infra_error`` with the
errors, never as a task failure. The memory and tasks are shipped once per actor (object
store), and abstractions are cached per (reference, task).
"""
from __future__ import annotations

import os
import socket
import time
from typing import Any

import ray

from ..abstraction import ABSTRACTORS
from ..agents.base import Reference
from ..agents.explorer import ReferenceFollowingExplorer
from ..config import CollectConfig
from ..envs import make_env
from ..envs.base import SimulatorUnavailable
from ..envs.faults import FaultInjectingEnv
from ..episode import run_episode
from ..images import encode_png
from ..records import Task, Trajectory
from .guarded_env import GuardedEnv
from .plan import PlannedEpisode

def make_policy(cfg: CollectConfig, action_templates: list[str]):
    if cfg.policy == "mllm":
        from ..agents.mllm_client import MllmClient
        from ..agents.mllm_policy import MllmPolicy

        return MllmPolicy(MllmClient(cfg.mllm), action_templates)
    return ReferenceFollowingExplorer(**cfg.explorer.model_dump())


@ray.remote
class RolloutWorker:
    def __init__(self, cfg: CollectConfig, env_name: str, env_kwargs: dict, tasks: list[Task], memory: list[Trajectory], index: int):
        self.cfg = cfg
        self.env_name = env_name
        self.tasks = {t.task_id: t for t in tasks}
        self.memory = {t.traj_id: t for t in memory}
        self.worker_id = f"w{index}@{socket.gethostname()}:{os.getpid()}"

        def factory():
            env = make_env(env_name, **env_kwargs)
            return FaultInjectingEnv(env, cfg.fault_injection) if cfg.fault_injection else env

        self.env = GuardedEnv(factory, cfg.faults.step_timeout_s, cfg.faults.episode_timeout_s)
        self.policy = make_policy(cfg, self.env.action_templates())
        self._abstractions: dict[tuple[str, str, str], Reference] = {}

    def ready(self) -> str:
        return self.worker_id

    def _reference(self, traj_id: str | None, task: Task, form: str) -> Reference | None:
        if traj_id is None:
            return None
        key = (traj_id, task.task_id, form)
        if key not in self._abstractions:
            traj = self.memory[traj_id]
            self._abstractions[key] = Reference(traj.traj_id, traj.instruction, ABSTRACTORS[form](traj, task))
        return self._abstractions[key]

    def run(self, ep: PlannedEpisode, actor_deaths: int = 0) -> dict[str, Any]:
        task = self.tasks[ep.task_id]
        reference = self._reference(ep.reference_id, task, ep.reference_form)
        retrieve = (lambda t, k, obs: reference) if reference is not None else None
        start, errors = time.monotonic(), []
        for attempt in range(1, self.cfg.faults.max_attempts + 1):
            if hasattr(self.env.env, "arm"):
                self.env.env.arm(ep.episode_id, attempt, actor_deaths)
            try:
                frames: list = []
                env = _Recorder(self.env, frames, first_only=not self.cfg.store_images)
                result = run_episode(env, self.policy, task, ep.seed, self.cfg.episode.horizon_per_subtask, retrieve)
            except SimulatorUnavailable:
                raise  # no simulator on this machine at all: the job stops (retrying cannot help)
            except Exception as e:  # noqa: BLE001 - any failure here is infrastructure, not the agent
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                self.env.restart()
                continue
            status = "success" if result.success else "failure"
            return self._row(ep, task, status, result, attempt, "; ".join(errors) or None, start, frames)
        return self._row(ep, task, "infra_error", None, self.cfg.faults.max_attempts, "; ".join(errors), start, [])

    def _row(self, ep, task, status, result, attempts, error, start, frames) -> dict[str, Any]:
        return episode_row(
            ep, len(task.subtasks), status, result, attempts, error, time.monotonic() - start, self.worker_id,
            self.env_name, frames, self.cfg.store_images, self.policy.name,
        )  # fmt: skip


def episode_row(ep: PlannedEpisode, n_subtasks: int, status: str, result, attempts: int, error: str | None,
                wall_time_s: float, worker_id: str, env: str, frames=(), store_images: bool = False,
                policy: str = ReferenceFollowingExplorer.name) -> dict[str, Any]:  # fmt: skip
    """One row of the episodes table; ``result`` None is an episode with no outcome (infra_error)."""
    return {
        "episode_id": ep.episode_id,
        "task_id": ep.task_id,
        "subtask_index": None,
        "reference_id": ep.reference_id,
        "repeat": ep.repeat,
        "seed": ep.seed,
        "status": status,
        "success": bool(result and result.success),
        "subtask_successes": list(result.subtask_successes) if result else [False] * n_subtasks,
        "steps": result.steps if result else 0,
        "subtask_steps": list(result.subtask_steps) if result else [],
        "actions": result.actions if result else [],
        "feedback": result.feedback if result else [],
        "start_image": encode_png(frames[0]) if frames else None,
        "images": [encode_png(f) for f in frames] if store_images and result else None,
        "policy": policy,
        "env": env,
        "attempts": attempts,
        "error": error,
        "wall_time_s": wall_time_s,
        "worker_id": worker_id,
    }


class _Recorder:
    """Keeps the images of the current attempt: all of them, or the first observation only."""

    def __init__(self, env, frames: list, first_only: bool):
        self.env, self.frames, self.first_only = env, frames, first_only
        self.name = env.name

    def reset(self, task, seed):
        self.frames.clear()
        obs = self.env.reset(task, seed)
        self.frames.append(obs.image)
        return obs

    def step(self, action):
        obs, info = self.env.step(action)
        if not self.first_only:
            self.frames.append(obs.image)
        return obs, info

    def action_templates(self):
        return self.env.action_templates()

    def close(self):
        self.env.close()
