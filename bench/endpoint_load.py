"""A shared MLLM endpoint under load: N rollout actors, one job-wide budget and rate limit.

The endpoint is the FAKE OpenAI server of ``tests/fake_openai.py`` (a local HTTP server, no
LLM: no model is reachable from these machines), scripted to behave like a rate-limited API: over
``--rate`` requests a second it answers 429 with ``Retry-After``, and every ``--burst-every``-th
request starts a burst of 503s. Its answers are a fixed valid action, so what is measured is the
traffic, not the agent. The actors are the rollout service's own (:class:`RolloutWorker`: a
BabyAI simulator, the MLLM policy, its OpenAI client), all drawing from one
:data:`~mart_dist.agents.mllm.budget.BudgetActor`; the plan asks for more requests than the
budget holds, so the budget runs out and the rest of the episodes are infra errors.

Printed: requests the endpoint received against the budget (never over), the most in any
1-second window against the limit, episodes completed and infra errors (budget spent / endpoint
failures after retries), the endpoint's 429s and 503s, and the p50 / p99 latency of a chat call
(from asking to the answer: slot waits, Retry-After, retries and backoff included).

Usage: python bench/endpoint_load.py [--actors 8] [--rate 5] [--budget 300] [--memory DIR]
(without --memory a small memory is built in a temporary folder).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import ray

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fake_openai import FakeEndpoint, RateLimited  # noqa: E402

from mart_dist.agents.mllm.budget import BudgetActor  # noqa: E402
from mart_dist.config import AgentSettings, BenchmarkConfig, BuildMemoryConfig, PlanConfig, RayConfig  # noqa: E402
from mart_dist.jobs.build_memory import build_memory  # noqa: E402
from mart_dist.ray_runtime import init_ray  # noqa: E402
from mart_dist.rollout.plan import make_plan  # noqa: E402
from mart_dist.rollout.pool import RolloutPool  # noqa: E402
from mart_dist.rollout.spec import RolloutSpec  # noqa: E402
from mart_dist.rollout.worker import RolloutWorker  # noqa: E402


def max_in_window(times: list[float], window: float = 1.0) -> int:
    times, j, best = sorted(times), 0, 0
    for i, t in enumerate(times):
        while t - times[j] >= window:
            j += 1
        best = max(best, i - j + 1)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actors", type=int, default=8)
    ap.add_argument("--rate", type=float, default=5.0, help="the endpoint's limit, requests/s")
    ap.add_argument("--job-rate", type=float, default=None, help="mllm.requests_per_s (default: --rate); above it, 429s")
    ap.add_argument("--budget", type=int, default=300, help="mllm.max_requests, job-wide")
    ap.add_argument("--burst-every", type=int, default=40, help="every n-th request starts a 503 burst")
    ap.add_argument("--memory", type=Path, default=None)
    args = ap.parse_args()
    init_ray(RayConfig(num_cpus=2))
    memory = args.memory or Path(tempfile.mkdtemp(prefix="load-")) / "memory"
    if not (memory / "manifest.json").exists():
        bench = BenchmarkConfig(train_scenes=2, test_scenes=4, tasks_per_scene=3)
        build_memory(BuildMemoryConfig(output_dir=memory, benchmark=bench, store_images=True))
    server = RateLimited(lambda body: (200, "Action: MoveAhead"), per_s=args.rate, burst=2, burst_every=args.burst_every)
    endpoint = FakeEndpoint(responder=server)
    mllm = {"base_url": endpoint.url, "model": "fake", "api_key_env": None, "max_requests": args.budget}
    job_rate = args.job_rate or args.rate
    mllm.update(requests_per_s=job_rate, max_retries=4, backoff_base_s=0.2)
    agent = AgentSettings.model_validate({"policy": "mllm", "mllm": mllm})
    spec = RolloutSpec(memory_dir=memory, split="test", agent=agent, episode={"horizon_per_subtask": 6})
    pool = RolloutPool(spec)
    plan = make_plan(pool.tasks, pool.memory, PlanConfig(references_per_task=2, repeats=2))
    budget = BudgetActor.remote(args.budget, job_rate)
    tasks, mem = ray.put(pool.tasks), ray.put(pool.memory)
    env, kwargs = pool.env, pool.manifest["env_kwargs"]
    actors = [
        RolloutWorker.options(num_cpus=2 / args.actors).remote(spec, env, kwargs, mem, i, None, budget)
        for i in range(args.actors)
    ]
    ray.get([a.ready.remote() for a in actors])
    start = time.monotonic()
    shares = [plan[i :: args.actors] for i in range(args.actors)]
    records = [r for batch in ray.get([a.run_batch.remote(s, tasks) for a, s in zip(actors, shares)]) for r in batch]
    seconds = time.monotonic() - start
    latencies = [x for u in ray.get([a.mllm_usage.remote() for a in actors]) for x in u.call_latencies_s]
    stats = ray.get(budget.stats.remote())
    endpoint.close()
    sent = [r["t"] for r in endpoint.requests]
    spent = [r for r in records if not r.valid and "BudgetExhausted" in (r.error or "")]
    failed = [r for r in records if not r.valid and r not in spent]
    p50, p99 = (np.percentile(latencies, q) * 1000 for q in (50, 99))
    completed = [r for r in records if r.valid]
    n_ok = sum(r.success for r in completed)
    within = "within" if len(sent) <= args.budget else "OVER"
    rows = [
        ("actors", f"{args.actors}"),
        ("requests received by the endpoint", f"{len(sent)} (budget {args.budget}: {within})"),
        ("slots granted / refused by the budget", f"{stats['granted']} / {stats['refused']}"),
        ("Retry-After pauses of the whole job", f"{stats['pauses']}"),
        ("most requests in any 1 s", f"{max_in_window(sent)} (job limit {job_rate:g}/s, endpoint {args.rate:g}/s)"),
        ("endpoint replies: ok / 429 / 503", f"{server.counts['ok']} / {server.counts['429']} / {server.counts['5xx']}"),
        ("episodes planned / completed", f"{len(plan)} / {len(completed)}"),
        ("infra errors: budget spent / endpoint", f"{len(spent)} / {len(failed)}"),
        ("completed: success / failure (a fixed fake answer)", f"{sum(r.success for r in records)} / {len(completed) - n_ok}"),
        ("chat call latency p50 / p99", f"{p50:.0f} ms / {p99:.0f} ms over {len(latencies)} calls"),
        ("wall time", f"{seconds:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))


if __name__ == "__main__":
    main()
