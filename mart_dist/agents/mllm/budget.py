"""The job-wide MLLM request budget and rate limit that every rollout actor of a job shares.

``mllm.max_requests`` caps the requests a whole job sends (every attempt counts: retries are
requests the endpoint bills and rate-limits too), and ``mllm.requests_per_s`` spaces them. A
:class:`RequestBudget` keeps the account. In a job, one :data:`BudgetActor` holds it for all the
rollout actors; a client outside Ray (a test, a notebook) holds its own.

Slots are granted as a virtual schedule (GCRA): a granted request may start at
``max(now, next_free)``, and ``next_free`` then moves on by ``1 / requests_per_s``. The account
answers at once with how long to wait, and the client sleeps, so a slow request never blocks the
others' grants. A 429's ``Retry-After`` pauses every client of the job: no slot starts before it
has passed. A request refused because the budget is spent raises :class:`BudgetExhausted`, an
infrastructure error of its episode, never the agent's failure.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import ray

from .protocol import BudgetExhausted, MllmUnavailable


class RequestBudget:
    def __init__(self, max_requests: int | None, requests_per_s: float | None, clock: Callable[[], float] = time.monotonic):
        self.max_requests, self.interval = max_requests, (1.0 / requests_per_s if requests_per_s else 0.0)
        self.clock = clock
        self.granted = self.refused = self.pauses = self.spent_before = 0
        self.next_free = clock()

    def add_spent(self, n: int) -> None:
        """Requests this job sent before a restart (read back from its episode records)."""
        self.spent_before += n

    def acquire(self) -> float | None:
        """Seconds to wait before sending one request, or None when the budget is spent."""
        if self.max_requests is not None and self.spent_before + self.granted >= self.max_requests:
            self.refused += 1
            return None
        now = self.clock()
        start = max(now, self.next_free)
        self.next_free = start + self.interval
        self.granted += 1
        return start - now

    def pause(self, seconds: float) -> None:
        """The endpoint asked for ``seconds`` of quiet (Retry-After): no slot starts before then."""
        self.next_free = max(self.next_free, self.clock() + seconds)
        self.pauses += 1

    def stats(self) -> dict[str, int]:
        return {"granted": self.granted, "refused": self.refused, "pauses": self.pauses, "spent_before": self.spent_before}


BudgetActor = ray.remote(num_cpus=0)(RequestBudget)  # one per job; serial calls keep the account exact


class Limiter:
    """What a chat client calls before each request: a budget in this process, or the job's
    :data:`BudgetActor` (a handle)."""

    def __init__(self, budget, max_requests: int | None, sleep: Callable[[float], None] = time.sleep):
        self.budget, self.max_requests, self.sleep = budget, max_requests, sleep
        self.remote = isinstance(budget, ray.actor.ActorHandle)

    @classmethod
    def local(cls, cfg, sleep: Callable[[float], None] = time.sleep) -> Limiter:
        return cls(RequestBudget(cfg.max_requests, cfg.requests_per_s), cfg.max_requests, sleep)

    def acquire(self) -> None:
        try:
            wait = ray.get(self.budget.acquire.remote()) if self.remote else self.budget.acquire()
        except ray.exceptions.RayActorError as e:  # the job's account went with its node: nothing may be sent
            raise MllmUnavailable(f"the job's MLLM budget actor is gone ({type(e).__name__})") from None
        if wait is None:
            raise BudgetExhausted(f"request budget of {self.max_requests} spent (mllm.max_requests, shared by the whole job)")
        if wait > 0:
            self.sleep(wait)

    def pause(self, seconds: float) -> None:
        if self.remote:
            self.budget.pause.remote(seconds)  # no need to wait: the account orders it before later grants
        else:
            self.budget.pause(seconds)
