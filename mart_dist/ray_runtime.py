"""Connecting to Ray: the cluster when an address is given (or RAY_ADDRESS is set, as under
``ray job submit``), otherwise a local Ray sized by the config; and the actor slots that the
rollout and retrieval pools keep alive through lost actors and lost nodes."""

from __future__ import annotations

import os
import time
from collections import Counter

import ray
from ray.exceptions import RayActorError

from .config import RayConfig
from .console import capture_native_output
from .errors import JobFailed
from .profiling import phase


def init_ray(cfg: RayConfig) -> None:
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    capture_native_output()  # Ray's C++ core prints on fd 2 (its auth-token line, core_worker warnings)
    address = cfg.address or os.environ.get("RAY_ADDRESS")
    with phase("ray start"):
        if address:
            ray.init(address=address)
        else:
            # "local": a new Ray, never one found in /tmp/ray (a `ray start` or test cluster left behind)
            ray.init(address="local", num_cpus=cfg.num_cpus, include_dashboard=False)


def actor_count(cfg: RayConfig, n_items: int) -> int:
    return max(1, min(cfg.num_actors, n_items))


def actor_options(cfg: RayConfig) -> dict:
    """Resources of one simulator-holding actor (fractions let several share a CPU or GPU)."""
    return {"num_cpus": cfg.actor_num_cpus, "num_gpus": cfg.actor_num_gpus}


class NoCapacity(JobFailed):
    """No actor of a pool is alive and none could be placed in ``faults.no_capacity_timeout_s``."""


class ActorSlots:
    """The pool's actors by index: each is starting (its ``ready`` call not yet answered) or up.
    A dead actor is replaced at once, without waiting for the replacement to be placed."""

    def __init__(self, spawn, n: int, max_failed_starts: int, no_capacity_timeout_s: float):
        self.spawn, self.max_failed_starts, self.no_capacity_timeout_s = spawn, max_failed_starts, no_capacity_timeout_s
        self.actors: dict[int, tuple] = {}  # index -> (actor, generation)
        self._starting: dict = {}  # ready ObjectRef -> index
        self.replacements = 0
        self._failed_starts: Counter = Counter()
        self._idle_since = time.monotonic()
        for i in range(n):
            self._launch(i, 0)

    def _launch(self, i: int, gen: int) -> None:
        actor = self.spawn(i)
        self.actors[i] = (actor, gen)
        self._starting[actor.ready.remote()] = i

    def live(self) -> list[int]:
        starting = set(self._starting.values())
        return [i for i in self.actors if i not in starting]

    def starting(self) -> list:
        return list(self._starting)

    def started(self, ref) -> None:
        i = self._starting.pop(ref)
        try:
            ray.get(ref)
        except RayActorError as e:  # it died starting (its node lost, or its constructor failed)
            self._failed_starts[i] += 1
            if self._failed_starts[i] >= self.max_failed_starts:
                raise JobFailed(f"actor {i} died {self._failed_starts[i]} times while starting: {e}") from None
            self.died(i, self.actors[i][1])
            return
        self._failed_starts[i] = 0

    def died(self, i: int, gen: int) -> None:
        """The actor of slot ``i`` at generation ``gen`` is dead: replace it once (later news of the
        same death, from its other in-flight calls, changes nothing)."""
        actor, current = self.actors[i]
        if current != gen:
            return
        ray.kill(actor, no_restart=True)
        self._starting = {r: j for r, j in self._starting.items() if j != i}
        self._launch(i, gen + 1)
        self.replacements += 1
        self._idle_since = time.monotonic()

    def check_capacity(self, what_is_kept: str) -> None:
        """Called while no actor is up and work is queued: stop after the configured wait."""
        waited = time.monotonic() - self._idle_since
        if waited > self.no_capacity_timeout_s:
            raise NoCapacity(
                f"no actor could be placed for {waited:.0f} s (faults.no_capacity_timeout_s; `ray status` shows "
                f"the pending demand); {what_is_kept}"
            )

    def kill_all(self) -> None:
        for actor, _ in self.actors.values():
            ray.kill(actor, no_restart=True)
