"""The rollout actor: one long-lived simulator and one policy, episodes in, episode records out.

Under ``form: expert`` the policy is the backend's expert planner (build-memory): a solved episode
also yields its memory trajectory (milestones abstracted), and an episode the planner cannot
finish (it gave up, ran past ``planner.max_steps`` or ``planner.timeout_s``, or raised inside its
own code: minigrid's bot asserting on one task of 13,000) is a ``failure`` with its reason: a
dropped task. A looping or failed planner leaves the simulator in an unknown state, so it is
rebuilt; simulator errors are retried and then ``infra_error``, as for every policy. Whether an
exception was raised in the planner's code or in this project's is read off its traceback
(:func:`~mart_dist.envs.capabilities.planner_failure`).

Errors by kind (:mod:`mart_dist.errors`): a :class:`~mart_dist.errors.SimulatorError` (a crash,
a hang past its timeout) restarts the simulator inside the actor and retries the episode, up to
``faults.max_attempts``; an episode that still fails is recorded as ``infra_error`` with the
errors of its attempts. An :class:`~mart_dist.errors.EndpointError` (the MLLM failed past its
client's retries, or the budget is spent) records ``infra_error`` at once: a restart cannot
help. Anything else is a bug and propagates: the job stops with its traceback. The memory is
shipped once per actor (object store), each batch's tasks with the batch, and abstractions are
cached per (reference, task). With an MLLM agent each record's ``mllm`` holds that episode's share of the actor's
requests and tokens, and its judge's disagreements with the verifier. Every actor of a job draws its MLLM requests
from the job's one budget and rate limit (:mod:`mart_dist.agents.mllm.budget`).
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

from ..abstraction import ABSTRACTORS, MilestoneAbstractor
from ..agents.base import Reference
from ..agents.explorer import ReferenceFollowingExplorer
from ..config import AgentSettings
from ..envs import make_env
from ..envs.capabilities import Capabilities, capabilities, expert_planner, planner_failure
from ..envs.faults import Attempt, FaultInjectingEnv
from ..episode import EpisodeResult, run_episode
from ..errors import EndpointError, PlannerGaveUp, SimulatorError
from ..images import encode_png
from ..records import EpisodeRecord, EpisodeStatus, MllmUsage, Step, Task, Trajectory
from .guarded_env import GuardedEnv, SimulatorTimeout, time_limited
from .plan import PlannedEpisode
from .spec import RolloutSpec


@dataclass
class Agent:
    """What a rollout actor acts with: the policy, its optional success detector, the abstractor
    of each reference form, and the MLLM client they share (one request budget per actor)."""

    policy: Any
    detector: Any = None
    abstractors: dict = field(default_factory=lambda: dict(ABSTRACTORS))
    client: Any = None
    reference_images: int | None = None  # milestone images handed over with a reference (None: all)


def make_agent(
    settings: AgentSettings, caps: Capabilities, action_templates: list[str], cache_dir: Path | None = None, budget=None
) -> Agent:
    explorer = lambda: ReferenceFollowingExplorer(settings.explorer, caps)  # noqa: E731
    if not settings.uses_mllm():
        return Agent(explorer())
    from ..agents.mllm import make_client
    from ..agents.mllm_abstraction import MllmAbstractor
    from ..agents.mllm_policy import MllmPolicy, reference_image_limit
    from ..agents.success import MllmSuccessDetector

    client = make_client(settings.mllm, budget)
    policy = MllmPolicy(client, action_templates) if settings.policy == "mllm" else explorer()
    agent = Agent(policy, client=client, reference_images=reference_image_limit(settings.mllm.max_images))
    if settings.mllm.success_detection == "mllm":
        agent.detector = MllmSuccessDetector(client)
    if settings.abstraction == "mllm":
        agent.abstractors["abstraction"] = MllmAbstractor(
            client, settings.mllm.model, cache_dir, max_images=settings.mllm.max_images
        )
    return agent


class EpisodeRunner:
    """What a rollout actor holds and does, as a plain class: :data:`RolloutWorker` is its Ray
    actor, and ``bench/rollout_scaling.py`` runs it in-process to measure what Ray adds."""

    def __init__(
        self,
        spec: RolloutSpec,
        env_name: str,
        env_kwargs: dict,
        memory: list[Trajectory],
        index: int,
        cache_dir: Path | None = None,
        budget=None,  # the job's BudgetActor: one MLLM request budget and rate limit for every actor
    ):
        self.spec = spec
        self.env_name = env_name
        self.memory = {t.traj_id: t for t in memory}
        self.worker_id = f"w{index}@{socket.gethostname()}:{os.getpid()}"
        self.attempt = Attempt()
        caps = capabilities(env_name)
        if spec.agent.mllm.success_detection == "mllm":  # the agent's judge must not be told by the verifier
            env_kwargs = {**env_kwargs, "announce_subtasks": False}

        def factory():
            env = make_env(env_name, **env_kwargs)
            return FaultInjectingEnv(env, spec.fault_injection, self.attempt) if spec.fault_injection else env

        f = spec.faults
        self.env = GuardedEnv(factory, f.step_timeout_s, f.episode_timeout_s, caps.start_timeout_s(env_kwargs))
        if spec.form == "expert":
            self.planner, self.policy_name = expert_planner(env_name)
            self.planner_code = caps.planner_code
            if spec.fault_injection is not None and spec.fault_injection.fails_planner():
                from ..envs.planner_faults import FailingPlanner

                self.planner = FailingPlanner(self.planner, spec.fault_injection)
                self.planner_code = (*self.planner_code, FailingPlanner.__module__)
            self.agent, self.abstractor = Agent(None), MilestoneAbstractor()
        else:
            self.agent = make_agent(spec.agent, caps, self.env.action_templates(), cache_dir, budget)
            self.policy_name = self.agent.policy.name
        self.policy = self.agent.policy
        self._abstractions: dict[tuple[str, str, str], Reference] = {}

    def ready(self) -> str:
        return self.worker_id

    def mllm_usage(self):
        """This actor's MLLM client usage so far (None for a policy that asks no model)."""
        return self.agent.client.usage if self.agent.client is not None else None

    def _reference(self, traj_id: str | None, task: Task, form: str) -> Reference | None:
        if traj_id is None:
            return None
        key = (traj_id, task.task_id, form)
        if key not in self._abstractions:
            traj = self.memory[traj_id]
            self._abstractions[key] = Reference.of(traj, self.agent.abstractors[form](traj, task), self.agent.reference_images)
        return self._abstractions[key]

    def run_batch(
        self, episodes: list[PlannedEpisode], tasks: list[Task], actor_deaths: list[int] | None = None
    ) -> tuple[list[EpisodeRecord], list[Trajectory]]:
        """Several episodes in one call (one driver round trip for the batch), shipped with their
        ``tasks``: their records, and under ``form: expert`` the trajectories of the solved ones."""
        of = {t.task_id: t for t in tasks}
        deaths = actor_deaths or [0] * len(episodes)
        if self.spec.form == "expert":
            done = [self.run_expert(ep, of[ep.task_id], d) for ep, d in zip(episodes, deaths)]
            return [r for r, _ in done], [t for _, t in done if t is not None]
        return [self.run(ep, of[ep.task_id], d) for ep, d in zip(episodes, deaths)], []

    def run_expert(self, ep: PlannedEpisode, task: Task, actor_deaths: int = 0) -> tuple[EpisodeRecord, Trajectory | None]:
        p = self.spec.planner
        start, errors = time.monotonic(), []
        for attempt in range(1, self.spec.faults.max_attempts + 1):
            self.attempt.episode_id, self.attempt.number, self.attempt.actor_deaths = ep.episode_id, attempt, actor_deaths
            try:
                obs, actions, success = time_limited(p.timeout_s, self.planner, self.env.env, task, ep.seed, p.max_steps)
            except SimulatorTimeout as e:  # the planner looping (BabyAIBot was seen to): state unknown, rebuilt
                self.env.restart()
                return self._expert_record(ep, task, attempt, start, [], f"planner ran past planner.timeout_s: {e}"), None
            except PlannerGaveUp as e:
                return self._expert_record(ep, task, attempt, start, [], f"PlannerGaveUp: {e}"), None
            except SimulatorError as e:
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                self.env.restart()
                continue
            except Exception as e:  # the planner's own code failing on this task, or a bug
                reason = planner_failure(e, self.planner_code)
                if reason is None:
                    raise
                self.env.restart()
                return self._expert_record(ep, task, attempt, start, [], reason), None
            if not success:
                return self._expert_record(
                    ep, task, attempt, start, actions, f"planner did not finish within {p.max_steps} steps"
                ), None
            return self._expert_record(ep, task, attempt, start, actions, None), self._trajectory(task, obs, actions)
        wall = time.monotonic() - start
        n = len(task.subtasks)
        return EpisodeRecord.no_outcome(
            ep, n, "; ".join(errors), len(errors), self.policy_name, self.env_name, self.worker_id, wall
        ), None

    def _trajectory(self, task: Task, observations: list, actions: list[str]) -> Trajectory:
        steps = [
            Step(
                i,
                o.feedback,
                actions[i] if i < len(actions) else "",
                o.metadata_json(),
                encode_png(o.image) if self.spec.store_images else None,
            )
            for i, o in enumerate(observations)
        ]
        traj = Trajectory(
            f"{task.task_id}-{self.policy_name}",
            task.task_id,
            task.split,
            task.scene_id,
            task.instruction,
            self.policy_name,
            steps,
        )
        traj.abstraction = self.abstractor(traj, task)
        return traj

    def _expert_record(
        self, ep: PlannedEpisode, task: Task, attempts: int, start: float, actions: list[str], dropped: str | None
    ) -> EpisodeRecord:
        """A planner episode's record: lean (its steps live in the trajectory), the reason when dropped."""
        ok, n = dropped is None, len(task.subtasks)
        status = EpisodeStatus.SUCCESS if ok else EpisodeStatus.FAILURE
        wall = time.monotonic() - start
        return EpisodeRecord(
            ep.episode_id, ep.task_id, None, None, ep.repeat, ep.seed, status, ok, [ok] * n, len(actions), None, [], [],
            None, None, self.policy_name, self.env_name, attempts, dropped, wall, self.worker_id,
        )  # fmt: skip

    def run(self, ep: PlannedEpisode, task: Task, actor_deaths: int = 0) -> EpisodeRecord:
        start, errors, usage = time.monotonic(), [], _UsageMeter(self.agent.client)
        for attempt in range(1, self.spec.faults.max_attempts + 1):
            self.attempt.episode_id, self.attempt.number, self.attempt.actor_deaths = ep.episode_id, attempt, actor_deaths
            try:
                reference = self._reference(ep.reference_id, task, ep.reference_form)  # may ask the MLLM: inside the guard
                retrieve = (lambda t, k, obs, ref=reference: ref) if reference is not None else None
                frames: list = []
                env = _Recorder(self.env, frames, first_only=not self.spec.store_images)
                result = run_episode(
                    env, self.policy, task, ep.seed, self.spec.episode.horizon_per_subtask, retrieve, self.agent.detector
                )
            except EndpointError as e:  # no simulator restart can help
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                break
            except SimulatorError as e:
                errors.append(f"attempt {attempt}: {type(e).__name__}: {e}")
                self.env.restart()
                continue
            return self._record(
                ep, result, attempt, "; ".join(errors) or None, time.monotonic() - start, frames, usage.take(result)
            )
        wall = time.monotonic() - start
        return EpisodeRecord.no_outcome(
            ep,
            len(task.subtasks),
            "; ".join(errors),
            len(errors),
            self.policy_name,
            self.env_name,
            self.worker_id,
            wall,
            usage.take(None),
        )

    def _record(
        self,
        ep: PlannedEpisode,
        result: EpisodeResult,
        attempts: int,
        error: str | None,
        wall: float,
        frames,
        mllm: MllmUsage | None,
    ) -> EpisodeRecord:
        return EpisodeRecord(
            ep.episode_id,
            ep.task_id,
            None,
            ep.reference_id,
            ep.repeat,
            ep.seed,
            EpisodeStatus.SUCCESS if result.success else EpisodeStatus.FAILURE,
            result.success,
            list(result.subtask_successes),
            result.steps,
            list(result.subtask_steps),
            result.actions,
            result.feedback,
            encode_png(frames[0]) if frames else None,
            [encode_png(f) for f in frames] if self.spec.store_images else None,
            self.policy_name,
            self.env_name,
            attempts,
            error,
            wall,
            self.worker_id,
            mllm,
        )


RolloutWorker = ray.remote(EpisodeRunner)


class _UsageMeter:
    """An episode's share of the actor's MLLM usage (all attempts), plus the judge's counts."""

    def __init__(self, client):
        self.client = client
        self.start = dataclasses.replace(client.usage) if client is not None else None

    def take(self, result: EpisodeResult | None) -> MllmUsage | None:
        if self.client is None:
            return None
        now, then = self.client.usage, self.start
        judge = result.judge if result is not None and result.judge is not None else None
        return MllmUsage(
            requests=now.requests - then.requests,
            retries=now.retries - then.retries,
            prompt_tokens=now.prompt_tokens - then.prompt_tokens,
            completion_tokens=now.completion_tokens - then.completion_tokens,
            judge_calls=judge.calls if judge else 0,
            judge_false_positives=judge.false_positives if judge else 0,
            judge_false_negatives=judge.false_negatives if judge else 0,
        )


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
