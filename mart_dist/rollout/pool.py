"""The rollout service: ``RolloutPool(spec).run(plan, output_dir)``, the one way jobs run episodes.

The pool loads the memory and tasks of ``spec.memory_dir`` (checking that the backend supports
the spec's policy), owns the Ray actors, replaces dead ones, retries and writes the episode
records as atomic Parquet shards. Layout of an ``output_dir``::

    plan.json                   size and identity of the plan (a rerun must match it)
    episodes/part-*.parquet     episode records, written as work completes
    trajectories/part-*.parquet form expert: the solved episodes' memory trajectories (written
                                before the episode shard of the same name, which commits them)

Rerunning with the same ``output_dir`` skips every episode already on disk, so a job killed at
any point and rerun ends with exactly one record per planned episode. A dead actor is replaced
and its in-flight episodes are rescheduled; an episode that keeps killing actors ends as
``infra_error``. A worker that raises anything but an infrastructure error is a bug: the records
so far are flushed and the error propagates with the worker's traceback.

Under ``form: expert`` a task the planner dropped is an episode on disk like any other (a
``failure`` with its reason), so a resume does not run it again; each drop is logged with its
task id, and past ``planner.max_dropped_share`` of the plan the run stops (:class:`DropLimit`).
"""

from __future__ import annotations

import json
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import ray
from ray.exceptions import RayActorError, RayTaskError

from .. import console, profiling, schemas
from ..envs.capabilities import capabilities
from ..errors import InputError, SimulatorUnavailable, TooManyDropped
from ..ray_runtime import ActorSlots, actor_count, actor_options, init_ray
from ..records import EpisodeRecord, EpisodeStatus, MllmUsage, Task, Trajectory
from .plan import PlannedEpisode
from .spec import RolloutSpec
from .task_table import TaskTable
from .worker import RolloutWorker

FLUSH_SECONDS = 30.0


class PlanMismatch(InputError):
    """The output directory holds episodes of another plan."""


@dataclass
class RunStats:
    planned: int
    skipped: int  # already on disk when the run started
    ran: int
    replacements: int
    env_steps: int
    seconds: float  # since the actors were up


def load_inputs(
    memory_dir: Path, split: str, with_images: bool, expert: bool = False
) -> tuple[dict, TaskTable, list[Task], list[Trajectory]]:
    """(manifest, the split's tasks table, the tasks the planner solved, the split's memory).
    Without images the trajectories' pixels are dropped: the explorer needs poses and feedback,
    the MLLM the images. ``expert``: the memory being built, so no solved tasks and no memory
    (the tasks are read from the table a batch at a time)."""
    root = Path(memory_dir)
    manifest_path = root / "manifest.json"
    if not manifest_path.exists():
        raise schemas.SchemaError(f"{manifest_path}: no such file (run build-memory first)")
    manifest = json.loads(manifest_path.read_text())
    table = TaskTable(root / "tasks" / f"{split}.parquet")
    if expert:
        return manifest, table, [], []
    memory = schemas.read_records("memory", root / "memory" / f"{split}.parquet", Trajectory)
    if not with_images:
        for traj in memory:
            for s in traj.steps:
                s.image = None
    solved = {t.task_id for t in memory}
    return manifest, table, [t for t in table.all() if t.task_id in solved], memory


def existing_episodes(directory: Path) -> list[EpisodeRecord]:
    if not directory.exists() or not any(directory.glob("*.parquet")):
        return []
    return schemas.read_records("episodes", directory, EpisodeRecord)


DONE_COLUMNS = ["episode_id", "task_id", "status", "error", "mllm"]


def _done_episodes(directory: Path) -> pa.Table:
    """The ids, outcomes and MLLM usage of the episodes already in ``directory``."""
    if not directory.exists() or not any(directory.glob("*.parquet")):
        return schemas.to_arrow("episodes", []).select(DONE_COLUMNS)
    return schemas.read_columns("episodes", directory, DONE_COLUMNS)


class DropLimit:
    """Form expert: the tasks the planner dropped (status ``failure``, with the reason), against
    ``planner.max_dropped_share`` of the planned tasks. Past it, :meth:`check` raises
    :class:`~mart_dist.errors.TooManyDropped`; the drops on disk count, so a resume past the
    limit stops before it runs anything (raising the share, which names no output, lets it go on)."""

    def __init__(self, planned: int, share: float, episodes: Path, done: pa.Table):
        self.planned, self.share, self.episodes = planned, share, episodes
        self.allowed = int(share * planned + 1e-9)
        failed = done.filter(pc.equal(done.column("status"), EpisodeStatus.FAILURE.value))
        self.dropped = list(zip(failed.column("task_id").to_pylist(), failed.column("error").to_pylist()))

    def add(self, record: EpisodeRecord) -> None:
        if record.status == EpisodeStatus.FAILURE:
            self.dropped.append((record.task_id, record.error))
            console.note(f"dropped {record.task_id}: {record.error}")

    def check(self) -> None:
        if len(self.dropped) <= self.allowed:
            return
        first = "\n".join(f"  {task_id}: {reason}" for task_id, reason in self.dropped[:5])
        raise TooManyDropped(
            f"the planner dropped {len(self.dropped)} of {self.planned} tasks, more than planner.max_dropped_share = "
            f"{self.share:g} allows ({self.allowed}); the first:\n{first}\nThe episodes so far are kept in {self.episodes}. "
            "Fix the planner and rerun with --retry-dropped, or raise planner.max_dropped_share to accept the drops."
        )


def usage_totals(records: list[EpisodeRecord]) -> dict[str, int]:
    """MLLM requests, tokens and judge counts summed over ``records`` (zeros for the explorer)."""
    used = [r.mllm for r in records if r.mllm is not None]
    total = {f.name: sum(getattr(u, f.name) for u in used) for f in MllmUsage.__dataclass_fields__.values()}
    return {
        "mllm_requests": total["requests"],
        "mllm_prompt_tokens": total["prompt_tokens"],
        "mllm_completion_tokens": total["completion_tokens"],
        "judge_calls": total["judge_calls"],
        "judge_false_positives": total["judge_false_positives"],
        "judge_false_negatives": total["judge_false_negatives"],
    }


class ShardWriter:
    """Buffers episode records (and an expert's trajectories) and writes them as atomic Parquet
    shards: ``<out>/trajectories/part-N`` first, then ``<out>/episodes/part-N``, which commits them.
    A trajectory shard without its episode shard (a job killed in between) is removed at start."""

    def __init__(self, out: Path, every: int):
        self.dir, self.traj_dir, self.every = out / "episodes", out / "trajectories", every
        self.records: list[EpisodeRecord] = []
        self.trajectories: list[Trajectory] = []
        self.last = time.monotonic()
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in [*self.dir.glob(".*.tmp"), *self.traj_dir.glob(".*.tmp")]:  # left by a job killed mid-write
            stale.unlink()
        for orphan in self.traj_dir.glob("*.parquet"):
            if not (self.dir / orphan.name).exists():
                orphan.unlink()

    def add(self, records: list[EpisodeRecord], trajectories: list[Trajectory] = ()) -> None:
        self.records.extend(records)
        self.trajectories.extend(trajectories)
        if len(self.records) >= self.every or time.monotonic() - self.last > FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        if self.records:
            name = f"part-{time.time_ns()}.parquet"
            if self.trajectories:
                schemas.write_records("memory", self.trajectories, self.traj_dir / name)
            schemas.write_records("episodes", self.records, self.dir / name)
            self.records, self.trajectories = [], []
        self.last = time.monotonic()


class RolloutPool:
    def __init__(self, spec: RolloutSpec):
        self.spec = spec
        expert = spec.form == "expert"
        self.manifest, self.task_table, self.tasks, self.memory = load_inputs(
            spec.memory_dir, spec.split, spec.agent.uses_mllm(), expert
        )
        self.env = self.manifest["env"]
        self.budget = None  # the job's MLLM BudgetActor, made at the first run that needs it
        if not expert:  # every backend has its planner
            capabilities(self.env).check_policy(
                spec.agent.policy, f"{Path(spec.memory_dir) / 'manifest.json'} (env '{self.env}')"
            )

    def action_templates(self) -> list[str]:
        from ..envs import make_env

        env = make_env(self.env, **self.manifest["env_kwargs"])  # only for its action list; never reset
        try:
            return env.action_templates()
        finally:
            env.close()

    def estimate(self, plan: list[PlannedEpisode]):
        """The :class:`~mart_dist.agents.cost.Estimate` of ``plan`` with the spec's agent; sends nothing."""
        from ..agents.cost import estimate

        a = self.spec.agent
        if not a.uses_mllm():
            raise InputError(
                f"--dry-run estimates MLLM requests; this config's policy is '{a.policy}' and its abstraction "
                f"'{a.abstraction}' (set policy: mllm or abstraction: mllm)"
            )
        return estimate(plan, self.tasks, self.memory, self.spec.episode.horizon_per_subtask, self.action_templates(), a)

    def run(
        self, plan: list[PlannedEpisode], output_dir: Path, desc: str = "rollouts", records: bool = True
    ) -> tuple[list[EpisodeRecord], RunStats]:
        """Run the episodes of ``plan`` not yet in ``output_dir``; returns (every record on disk, stats).
        ``records=False`` returns no records: at 10^5 episodes they take a few hundred MB of the
        driver, so a caller that needs a few columns reads them from ``<output_dir>/episodes``."""
        out = Path(output_dir)
        self._check_plan(out, plan)
        done = _done_episodes(out / "episodes")
        done_ids = set(done.column("episode_id").to_pylist())
        strangers = done_ids - {e.episode_id for e in plan}
        if strangers:
            raise PlanMismatch(f"{out / 'episodes'}: {len(strangers)} episodes are not in this plan (another config wrote here)")
        todo = [e for e in plan if e.episode_id not in done_ids]
        # what this output_dir's episodes already asked the MLLM
        spent = pc.sum(pc.struct_field(done.column("mllm"), "requests")).as_py() or 0
        drops = None
        if self.spec.form == "expert":
            drops = DropLimit(len(plan), self.spec.planner.max_dropped_share, out / "episodes", done)
            drops.check()
        del done
        ran, replacements, steps, seconds = (0, 0, 0, 0.0)
        if todo:
            init_ray(self.spec.ray)  # its own phase, "ray start", when this starts Ray
            t0 = time.perf_counter()
            ran, replacements, steps, seconds = self._run(todo, out, len(plan), len(done_ids), spent, desc, drops)
            profiling.add("actor start-up", time.perf_counter() - t0 - seconds)
            profiling.add("rollouts", seconds)
        stats = RunStats(len(plan), len(done_ids), ran, replacements, steps, seconds)
        return existing_episodes(out / "episodes") if records else [], stats

    def _check_plan(self, out: Path, plan: list[PlannedEpisode]) -> None:
        """Episodes on disk are reused only for the same plan under the same spec identity."""
        ident = {
            "episodes": len(plan),
            "first": plan[0].episode_id if plan else None,
            "last": plan[-1].episode_id if plan else None,
            **self.spec.identity(),
        }
        path = out / "plan.json"
        if path.exists():
            old = json.loads(path.read_text())
            changed = sorted(k for k in ident if old.get(k) != ident[k])
            if changed:
                raise PlanMismatch(
                    f"{path}: output_dir holds another plan (differs in: {', '.join(changed)}); use a new output_dir"
                )
            return
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(ident, indent=2))

    def _run(
        self, todo: list[PlannedEpisode], out: Path, planned: int, skipped: int, spent: int, desc: str, drops: DropLimit | None
    ) -> tuple[int, int, int, float]:
        """Run ``todo``; returns (episodes run, actor replacements, env steps, seconds since the first actor was up).

        Each actor call runs a batch of up to ``episodes_per_call`` episodes (fewer driver
        wake-ups and transfers; smaller batches near the end), at most ``max_in_flight_per_actor``
        batches per actor, and only on actors that are up. A dead actor (its process or its node
        lost) costs every episode of its in-flight batches one death; they go back to the front of
        the queue that every live actor draws from, until ``faults.max_actor_deaths``. Its
        replacement is asked for but never waited on: when no capacity returns (a lost node), the
        survivors finish the queue; when it does, the replacement joins."""
        spec = self.spec
        n_sub = self.task_table.n_subtasks
        memory_ref = ray.put(self.memory)
        cache_dir = out / "abstractions"
        budget = self._budget(spent)

        def spawn(i: int):
            return RolloutWorker.options(**actor_options(spec.ray)).remote(
                spec, self.env, self.manifest["env_kwargs"], memory_ref, i, cache_dir, budget
            )

        f = spec.faults
        slots = ActorSlots(spawn, actor_count(spec.ray, len(todo)), f.max_actor_deaths, f.no_capacity_timeout_s)
        inflight: dict = {}  # ObjectRef -> (actor index, generation, batch of episodes)
        queue: deque[PlannedEpisode] = deque(todo)
        deaths: Counter = Counter()
        writer = ShardWriter(out, spec.shard_episodes)
        progress = _Progress(console.progress(total=planned, initial=skipped, desc=desc, unit="ep", smoothing=0.05))
        try:
            while queue or inflight:
                live = slots.live()
                if queue and not live and not inflight:
                    slots.check_capacity(f"{len(queue)} episodes left; those done are in {out / 'episodes'}: rerun to resume")
                for i in live:
                    actor, gen = slots.actors[i]
                    while queue and sum(1 for v in inflight.values() if v[0] == i) < spec.max_in_flight_per_actor:
                        batch = [queue.popleft() for _ in range(self._batch_size(len(queue), len(live)))]
                        tasks = self.task_table.take(list(dict.fromkeys(e.task_id for e in batch)))
                        inflight[actor.run_batch.remote(batch, tasks, [deaths[e.episode_id] for e in batch])] = (i, gen, batch)
                ready, _ = ray.wait(list(inflight) + slots.starting(), num_returns=1, timeout=1.0)
                for ref in ready:
                    if ref not in inflight:
                        slots.started(ref)
                        if not progress.ran:  # episodes/s counts from the actors being up
                            progress.t0 = time.monotonic()
                        continue
                    i, gen, batch = inflight.pop(ref)
                    try:
                        records, trajectories = ray.get(ref)
                    except RayActorError as e:
                        slots.died(i, gen)
                        records, trajectories = [], []
                        for ep in reversed(batch):  # back to the front of the queue, in plan order
                            deaths[ep.episode_id] += 1
                            if deaths[ep.episode_id] < spec.faults.max_actor_deaths:
                                queue.appendleft(ep)
                            else:
                                records.append(self._died(ep, n_sub[ep.task_id], deaths[ep.episode_id], e))
                    except RayTaskError as e:
                        if isinstance(e.cause, SimulatorUnavailable):  # a setup problem: say what to do, no traceback
                            raise type(e.cause)(f"{self.env}: {e.cause} (episodes so far are kept in {out})") from None
                        raise  # a bug in the worker or the agent: stop, with the worker's traceback
                    writer.add(records, trajectories)  # a batch goes to one shard with its trajectories
                    for record in records:
                        progress.add(record)
                        if drops is not None:
                            drops.add(record)
                    if drops is not None:
                        drops.check()
        finally:
            writer.flush()  # whatever completed is kept, also on Ctrl-C or a bug
            progress.bar.close()
            slots.kill_all()
        return progress.ran, slots.replacements, progress.steps, time.monotonic() - progress.t0

    def _budget(self, spent: int):
        """The job's one MLLM budget and rate limit (every run of this pool, every actor), charged
        with the ``spent`` requests of the episodes already on disk; None when the agent asks no model."""
        m = self.spec.agent.mllm
        if not self.spec.agent.uses_mllm() or (m.max_requests is None and m.requests_per_s is None):
            return None
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        from ..agents.mllm.budget import BudgetActor

        if self.budget is None:  # on the driver's node: a lost worker node must not take the account with it
            here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
            self.budget = BudgetActor.options(scheduling_strategy=here).remote(m.max_requests, m.requests_per_s)
        self.budget.add_spent.remote(spent)
        return self.budget

    def _batch_size(self, queued: int, actors: int) -> int:
        """``episodes_per_call``, shrinking towards the end of the queue (a share of what is left per
        call slot) so that the actors finish together instead of one idling through another's last batch."""
        slots = actors * self.spec.max_in_flight_per_actor
        return max(1, min(self.spec.episodes_per_call, -(-queued // slots)))

    def _died(self, ep: PlannedEpisode, n_subtasks: int, deaths: int, e: Exception) -> EpisodeRecord:
        error = f"actor died {deaths} times: {type(e).__name__}"
        policy = capabilities(self.env).planner_source if self.spec.form == "expert" else self.spec.agent.policy
        return EpisodeRecord.no_outcome(ep, n_subtasks, error, 0, policy, self.env, "driver")


class _Progress:
    """The run's counters and its progress bar (SR so far, infra errors, episodes/s)."""

    def __init__(self, bar):
        self.bar, self.t0 = bar, time.monotonic()
        self.ran = self.steps = self.successes = self.valid = self.infra = 0

    def add(self, record: EpisodeRecord) -> None:
        self.ran += 1
        self.steps += record.steps
        if record.valid:
            self.valid += 1
            self.successes += record.success
        else:
            self.infra += 1
        self.bar.update(1)
        rate = f"{self.ran / (time.monotonic() - self.t0):.1f}/s"
        self.bar.set_postfix(sr=f"{self.successes / max(self.valid, 1):.2f}", infra=self.infra, eps=rate, refresh=False)
