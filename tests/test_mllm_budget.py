"""The job-wide MLLM budget and rate limit, and Retry-After, against the FAKE endpoint of
tests/fake_openai.py (a local HTTP server, no LLM)."""

import email.utils
import time

import pytest
from fake_openai import FakeEndpoint, RateLimited

from mart_dist.agents.mllm import BudgetExhausted, user_message
from mart_dist.agents.mllm.budget import Limiter, RequestBudget
from mart_dist.agents.mllm.openai_api import OpenAIChatClient, retry_after_s
from mart_dist.config import CollectConfig, MllmConfig
from mart_dist.jobs.collect import collect_preferences
from mart_dist.rollout.pool import existing_episodes


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_the_account_spaces_grants_refuses_past_the_budget_and_pauses():
    clock = Clock()
    b = RequestBudget(max_requests=5, requests_per_s=4, clock=clock)
    assert [b.acquire() for _ in range(3)] == [0.0, 0.25, 0.5]  # a virtual schedule at 4/s
    clock.t += 1.0
    assert b.acquire() == 0.0  # idle time is not banked as a burst
    b.pause(2.0)
    assert b.acquire() == pytest.approx(2.0)  # Retry-After holds every client
    assert b.acquire() is None and b.stats()["refused"] == 1  # 5 granted: spent
    resumed = RequestBudget(max_requests=5, requests_per_s=None, clock=clock)
    resumed.add_spent(4)  # what the episodes on disk already spent
    assert resumed.acquire() == 0.0 and resumed.acquire() is None


def test_retry_after_in_seconds_milliseconds_and_as_a_date():
    class E:
        def __init__(self, headers):
            self.response = type("R", (), {"headers": headers})()

    assert retry_after_s(E({"retry-after": "3"})) == 3.0
    assert retry_after_s(E({"retry-after-ms": "250", "retry-after": "3"})) == 0.25
    date = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 25 < retry_after_s(E({"retry-after": date})) <= 30
    assert retry_after_s(E({"retry-after": "soon"})) is None and retry_after_s(E({})) is None


def test_a_429s_retry_after_is_waited_out_by_the_client_and_its_limiter(monkeypatch):
    ep = FakeEndpoint([(429, "slow down", {"Retry-After": "2"}), (200, "Action: MoveAhead")])
    sleeps = []
    try:
        cfg = MllmConfig(base_url=ep.url, model="fake", api_key_env=None, backoff_base_s=0.01)
        client = OpenAIChatClient(cfg, sleep=sleeps.append)
        assert client.chat([user_message("hi")]) == "Action: MoveAhead"
    finally:
        ep.close()
    assert sleeps[0] >= 2.0  # not the 0.01 s backoff
    assert client.limiter.budget.stats()["pauses"] == 1 and client.usage.requests == 2


def test_a_budget_outside_ray_is_the_clients_own():
    limiter = Limiter.local(MllmConfig(max_requests=1))
    limiter.acquire()
    with pytest.raises(BudgetExhausted, match="shared by the whole job"):
        limiter.acquire()


def _max_in_window(times, window):
    times = sorted(times)
    j, best = 0, 0
    for i, t in enumerate(times):
        while t - times[j] >= window:
            j += 1
        best = max(best, i - j + 1)
    return best


def test_every_actor_of_a_job_draws_from_one_budget_and_one_rate(small_memory, tmp_path, ray_local):
    """4 rollout actors of MLLM episodes, a job-wide budget of 60 requests at 20/s, an endpoint
    that answers 429 + Retry-After over 20/s and a 503 burst: the endpoint sees at most 60
    requests (each counted in an episode record), never a pace above the limit, and the
    episodes the budget could not pay for are infra errors, not failures."""
    server = RateLimited(lambda body: (200, "Action: MoveAhead"), per_s=20, burst=2, burst_every=25, burst_len=2)
    ep = FakeEndpoint(responder=server)
    try:
        cfg = CollectConfig.model_validate(
            {
                "memory_dir": str(small_memory),
                "output_dir": str(tmp_path / "collect"),
                "policy": "mllm",
                "mllm": {
                    "base_url": ep.url,
                    "model": "fake",
                    "api_key_env": None,
                    "max_requests": 60,
                    "requests_per_s": 20,
                    "max_retries": 3,
                    "backoff_base_s": 0.05,
                },
                "plan": {"references_per_task": 2, "repeats": 2, "max_tasks": 2},
                "episode": {"horizon_per_subtask": 8},
                "ray": {"num_actors": 4, "actor_num_cpus": 0.25},
                "mlflow": {"enabled": False},
                "episodes_per_call": 1,
            }
        )
        collect_preferences(cfg)
    finally:
        ep.close()
    rows = existing_episodes(tmp_path / "collect" / "episodes")
    sent = [r["t"] for r in ep.requests]
    assert len(sent) <= 60 and len(sent) == sum(r.mllm.requests for r in rows)  # every request on record
    assert _max_in_window(sent, 1.0) <= 20 + 1  # the job's pace, whatever the number of actors
    broke = [r for r in rows if not r.valid]
    assert broke and all("budget" in r.error for r in broke if "BudgetExhausted" in r.error)
    assert all(r.status != "failure" or r.error is None for r in rows)  # a spent budget is never a task failure
    assert len({r.worker_id for r in rows}) == 4
