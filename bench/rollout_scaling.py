"""Rollout throughput on this machine, as ratios measured in one run (machines are noisy).

  1. aggregate env steps/s with 2 actors vs 1 actor            (goal >= 1.85x on 2 cores)
  2. the Ray path (1 actor) vs the same work in-process         (goal >= 0.95x)

"The same work" is the rollout actor's own class (:class:`EpisodeRunner`: guarded simulator,
fault handling, episode records with their PNG o_1) called in a plain loop, so ratio 2 is what
Ray adds. A bare ``run_episode`` loop (no guard, no records) is printed beside it for scale.

"2 processes" runs half the plan in each of two plain processes (no Ray): the scaling this
machine's two cores allow, the ceiling for the 2-actor ratio.

The modes take turns for ``--rounds`` rounds and each mode's median is used: this machine's
speed drifts by 10-20% within a minute, which a single pass of one mode after another would
read as a difference between modes. Ray is started before the first round, so every mode runs
beside Ray's own processes. The driver's CPU time is printed for the Ray modes: on 2 cores it
is taken from the actors.

Usage: python bench/rollout_scaling.py [--memory runs/local] [--tasks 30] [--rounds 3]
The memory must exist (mart build-memory); the same planned episodes run in every mode.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import tempfile
import time
from pathlib import Path

from mart_dist.abstraction import MilestoneAbstractor
from mart_dist.agents.base import Reference
from mart_dist.agents.explorer import ReferenceFollowingExplorer
from mart_dist.config import PlanConfig, RayConfig
from mart_dist.envs import make_env
from mart_dist.envs.capabilities import capabilities
from mart_dist.episode import run_episode
from mart_dist.ray_runtime import init_ray
from mart_dist.rollout.plan import make_plan
from mart_dist.rollout.pool import RolloutPool
from mart_dist.rollout.spec import RolloutSpec
from mart_dist.rollout.worker import EpisodeRunner


def bare_loop(pool: RolloutPool, plan) -> tuple[float, float]:
    """The plan's episodes in a bare loop: one simulator, one explorer, no guard, no records."""
    spec = pool.spec
    by_task, by_traj = {t.task_id: t for t in pool.tasks}, {t.traj_id: t for t in pool.memory}
    env = make_env(pool.env, **pool.manifest["env_kwargs"])
    policy, ab = ReferenceFollowingExplorer(spec.agent.explorer, capabilities(pool.env)), MilestoneAbstractor()
    start, steps = time.perf_counter(), 0
    for ep in plan:
        task = by_task[ep.task_id]
        ref = None
        if ep.reference_id:
            traj = by_traj[ep.reference_id]
            ref = Reference(traj.traj_id, traj.instruction, ab(traj, task))
        r = run_episode(
            env, policy, task, ep.seed, spec.episode.horizon_per_subtask, (lambda t, k, o, ref=ref: ref) if ref else None
        )
        steps += r.steps
    elapsed = time.perf_counter() - start
    return steps / elapsed, elapsed


def _runner(pool: RolloutPool) -> EpisodeRunner:
    return EpisodeRunner(pool.spec, pool.env, pool.manifest["env_kwargs"], pool.memory, 0)


def in_process(pool: RolloutPool, plan) -> tuple[float, float]:
    """The plan on one rollout actor's class, called in a plain loop (no Ray)."""
    runner = _runner(pool)
    start = time.perf_counter()
    records, _ = runner.run_batch(plan, pool.tasks)
    elapsed = time.perf_counter() - start
    return sum(r.steps for r in records) / elapsed, elapsed


def _process_half(pool: RolloutPool, plan, barrier, results) -> None:
    runner = _runner(pool)
    barrier.wait()  # both processes start their clocks together, after their setup
    start = time.perf_counter()
    records, _ = runner.run_batch(plan, pool.tasks)
    results.put((sum(r.steps for r in records), time.perf_counter() - start))


def two_processes(pool: RolloutPool, plan) -> tuple[float, float]:
    """Half the plan each in two plain processes, no Ray: what this machine's two cores give."""
    ctx = multiprocessing.get_context("spawn")  # not fork: the parent holds Ray's threads
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_process_half, args=(pool, plan[i::2], barrier, results)) for i in range(2)]
    for proc in procs:
        proc.start()
    done = [results.get() for _ in procs]
    for proc in procs:
        proc.join()
    elapsed = max(t for _, t in done)
    return sum(s for s, _ in done) / elapsed, elapsed


def on_ray(spec: RolloutSpec, plan, actors: int) -> tuple[float, float, float, float]:
    """(env steps/s, seconds, actors' busy share, driver CPU seconds) of the plan on the rollout service."""
    pool = RolloutPool(spec.model_copy(update={"ray": spec.ray.model_copy(update={"num_actors": actors})}))
    with tempfile.TemporaryDirectory() as d:
        cpu = time.process_time()
        records, stats = pool.run(plan, Path(d) / "rollouts")
        cpu = time.process_time() - cpu
    busy = sum(r.wall_time_s for r in records)
    return stats.env_steps / stats.seconds, stats.seconds, busy / (stats.seconds * actors), cpu


def main() -> None:
    from inputs import MEMORY, require

    ap = argparse.ArgumentParser()
    ap.add_argument("--memory", default="runs/local")
    ap.add_argument("--tasks", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes-per-call", type=int, default=RolloutSpec.model_fields["episodes_per_call"].default)
    args = ap.parse_args()
    require(
        (
            Path(args.memory) / "tasks" / "train.parquet",
            MEMORY,
        )
    )
    spec = RolloutSpec(
        memory_dir=args.memory,
        split="train",
        ray=RayConfig(num_cpus=2, actor_num_cpus=1.0, num_actors=2),
        shard_episodes=10_000,
        episodes_per_call=args.episodes_per_call,
    )
    pool = RolloutPool(spec)
    plan = make_plan(pool.tasks, pool.memory, PlanConfig(references_per_task=4, repeats=2, max_tasks=args.tasks))
    init_ray(spec.ray)
    modes = {
        "bare loop": lambda: (*bare_loop(pool, plan), None, None),
        "in-process": lambda: (*in_process(pool, plan), None, None),
        "Ray, 1 actor": lambda: on_ray(spec, plan, 1),
        "Ray, 2 actors": lambda: on_ray(spec, plan, 2),
        "2 processes": lambda: (*two_processes(pool, plan), None, None),
    }
    runs: dict[str, list[tuple]] = {m: [] for m in modes}
    for _ in range(args.rounds):
        for name, run in modes.items():
            runs[name].append(run())
    rate = {m: statistics.median(r[0] for r in rs) for m, rs in runs.items()}
    print(f"{len(plan)} episodes per mode and round, {args.rounds} rounds, {spec.episodes_per_call} episodes per actor call")
    for name, rs in runs.items():
        line = f"{name:14s}: median {rate[name]:6.0f} env steps/s  (rounds: {', '.join(f'{r[0]:.0f}' for r in rs)})"
        if rs[0][2] is not None:
            busy, cpu = statistics.median(r[2] for r in rs), statistics.median(r[3] / r[1] for r in rs)
            line += f"; actors busy {busy:.0%}, driver CPU {cpu:.0%} of wall"
        print(line)
    r_scale, r_ray = rate["Ray, 2 actors"] / rate["Ray, 1 actor"], rate["Ray, 1 actor"] / rate["in-process"]
    print(f"2 actors / 1 actor       = {r_scale:.2f}x  (goal >= 1.85x) {'OK' if r_scale >= 1.85 else 'MISSED'}")
    print(f"Ray 1 actor / in-process = {r_ray:.2f}x  (goal >= 0.95x) {'OK' if r_ray >= 0.95 else 'MISSED'}")
    print(f"Ray 1 actor / bare loop  = {rate['Ray, 1 actor'] / rate['bare loop']:.2f}x  (no goal: no guard, no records)")
    print(
        f"2 processes / in-process = {rate['2 processes'] / rate['in-process']:.2f}x  "
        "(no goal: this machine's own two-core scaling, no Ray)"
    )
    if r_scale < 1.85 or r_ray < 0.95:
        print(
            "where time goes: 'actors busy' is the share of wall time the actors spent inside episodes; the rest "
            "is scheduling and result transfer. On 2 cores the driver, raylet and GCS share the CPUs with the "
            "actors, so per-episode time inside busy actors also grows with 2 actors."
        )


if __name__ == "__main__":
    main()
