"""The rollout actor: one long-lived simulator and one policy, episodes in, episode rows out.

A simulator that raises or hangs is restarted inside the actor and the episode retried, up to
``faults.max_attempts``; an episode that still fails is returned as ``infra_error`` with the
errors, never as a task failure. An MLLM that fails past its client's retries (or a spent
budget) ends the episode as ``infra_error`` at once: restarting the simulator cannot help. The
memory and tasks are shipped once per actor (object store), and abstractions are cached per
(reference, task). With an MLLM agent each row's ``mllm`` column holds that episode's share of
the actor's requests and tokens, and its judge's disagreements with the verifier.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from ..abstraction import ABSTRACTORS
from ..agents.base import Reference
from ..agents.explorer import ReferenceFollowingExplorer
from ..agents.mllm_client import MllmUnavailable
from ..config import CollectConfig
from ..envs import make_env
from ..envs.base import SimulatorUnavailable
from ..envs.faults import FaultInjectingEnv
from ..episode import run_episode
from ..images import encode_png
from ..records import Task, Trajectory
from .guarded_env import GuardedEnv
from .plan import PlannedEpisode


@dataclass
class Agent:
    """What a rollout actor acts with: the policy, its optional success detector, the abstractor
    of each reference form, and the MLLM client they share (one request budget per actor)."""

    policy: Any
    detector: Any = None
    abstractors: dict = field(default_factory=lambda: dict(ABSTRACTORS))
    client: Any = None
    reference_images: int | None = None  # milestone images handed over with a reference (None: all)


def make_agent(cfg: CollectConfig, action_templates: list[str], cache_dir: Path | None = None) -> Agent:
    if not cfg.uses_mllm():
        return Agent(ReferenceFollowingExplorer(**cfg.explorer.model_dump()))
    from ..agents.mllm_abstraction import MllmAbstractor
    from ..agents.mllm_client import make_client
    from ..agents.mllm_policy import MllmPolicy, reference_image_limit
    from ..agents.success import MllmSuccessDetector

    client = make_client(cfg.mllm)
    agent = Agent(MllmPolicy(client, action_templates) if cfg.policy == "mllm" else ReferenceFollowingExplorer(**cfg.explorer.model_dump()),
                  client=client, reference_images=reference_image_limit(cfg.mllm.max_images))  # fmt: skip
    if cfg.mllm.success_detection == "mllm":
        agent.detector = MllmSuccessDetector(client)
    if cfg.abstraction == "mllm":
        agent.abstractors["abstraction"] = MllmAbstractor(client, cfg.mllm.model, cache_dir, max_images=cfg.mllm.max_images)
    return agent


@ray.remote
class RolloutWorker:
    def __init__(self, cfg: CollectConfig, env_name: str, env_kwargs: dict, tasks: list[Task], memory: list[Trajectory], index: int):
        self.cfg = cfg
        self.env_name = env_name
        self.tasks = {t.task_id: t for t in tasks}
        self.memory = {t.traj_id: t for t in memory}
        self.worker_id = f"w{index}@{socket.gethostname()}:{os.getpid()}"

        if cfg.mllm.success_detection == "mllm":  # the agent's judge must not be told by the verifier
            env_kwargs = {**env_kwargs, "announce_subtasks": False}

        def factory():
            env = make_env(env_name, **env_kwargs)
            return FaultInjectingEnv(env, cfg.fault_injection) if cfg.fault_injection else env

        self.env = GuardedEnv(factory, cfg.faults.step_timeout_s, cfg.faults.episode_timeout_s)
        self.agent = make_agent(cfg, self.env.action_templates(), Path(cfg.output_dir) / "abstractions")
        self.policy = self.agent.policy
        self._abstractions: dict[tuple[str, str, str], Reference] = {}

    def ready(self) -> str:
        return self.worker_id

    def _reference(self, traj_id: str | None, task: Task, form: str) -> Reference | None:
        if traj_id is None:
            return None
        key = (traj_id, task.task_id, form)
        if key not in self._abstractions:
            traj = self.memory[traj_id]
            self._abstractions[key] = Reference.of(traj, self.agent.abstractors[form](traj, task), self.agent.reference_images)
        return self._abstractions[key]

    def run(self, ep: PlannedEpisode, actor_deaths: int = 0) -> dict[str, Any]:
        task = self.tasks[ep.task_id]
        start, errors, usage = time.monotonic(), [], _UsageMeter(self.agent.client)
        for attempt in range(1, self.cfg.faults.max_attempts + 1):
            if hasattr(self.env.env, "arm"):
                self.env.env.arm(ep.episode_id, attempt, actor_deaths)
            try:
                reference = self._reference(ep.reference_id, task, ep.reference_form)  # may ask the MLLM: inside the guard
                retrieve = (lambda t, k, obs: reference) if reference is not None else None
                frames: list = []
                env = _Recorder(self.env, frames, first_only=not self.cfg.store_images)
                result = run_episode(env, self.policy, task, ep.seed, self.cfg.episode.horizon_per_subtask, retrieve, self.agent.detector)
            except SimulatorUnavailable:
                raise  # no simulator on this machine at all: the job stops (retrying cannot help)
            except MllmUnavailable as e:  # the endpoint failed past its own retries: no simulator restart needed
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                break
            except Exception as e:  # noqa: BLE001 - any failure here is infrastructure, not the agent
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                self.env.restart()
                continue
            status = "success" if result.success else "failure"
            return self._row(ep, task, status, result, attempt, "; ".join(errors) or None, start, frames, usage.row(result))
        return self._row(ep, task, "infra_error", None, len(errors), "; ".join(errors), start, [], usage.row(None))

    def _row(self, ep, task, status, result, attempts, error, start, frames, mllm) -> dict[str, Any]:
        row = episode_row(
            ep, len(task.subtasks), status, result, attempts, error, time.monotonic() - start, self.worker_id,
            self.env_name, frames, self.cfg.store_images, self.policy.name,
        )  # fmt: skip
        return {**row, "mllm": mllm}


class _UsageMeter:
    """An episode's share of the actor's MLLM usage (all attempts), plus the judge's counts."""

    def __init__(self, client):
        self.client = client
        self.start = dataclasses.replace(client.usage) if client is not None else None

    def row(self, result) -> dict[str, int] | None:
        if self.client is None:
            return None
        now, then = self.client.usage, self.start
        judge = result.judge if result is not None and result.judge is not None else None
        return {
            "requests": now.requests - then.requests,
            "retries": now.retries - then.retries,
            "prompt_tokens": now.prompt_tokens - then.prompt_tokens,
            "completion_tokens": now.completion_tokens - then.completion_tokens,
            "judge_calls": judge.calls if judge else 0,
            "judge_false_positives": judge.false_positives if judge else 0,
            "judge_false_negatives": judge.false_negatives if judge else 0,
        }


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
        "mllm": None,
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
