"""An environment behind per-call and per-episode timeouts, restartable in place.

Calls run on a daemon thread owned by the current simulator instance. A call that does not
return within ``step_timeout_s`` raises :class:`SimulatorTimeout`; the stuck thread is
abandoned with its simulator and ``restart()`` builds a fresh pair. Daemon threads cannot keep
the actor process alive at exit, so a hung simulator never blocks shutdown.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable

from ..envs.base import Environment


class SimulatorTimeout(TimeoutError):
    pass


class _Caller:
    def __init__(self) -> None:
        self._in: queue.Queue = queue.Queue()
        self._out: queue.Queue = queue.Queue()
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self) -> None:
        while True:
            fn, args = self._in.get()
            try:
                self._out.put((True, fn(*args)))
            except BaseException as e:  # noqa: BLE001 - handed back to the caller
                self._out.put((False, e))

    def call(self, timeout: float, fn: Callable, *args: Any) -> Any:
        self._in.put((fn, args))
        try:
            ok, value = self._out.get(timeout=timeout)
        except queue.Empty:
            raise SimulatorTimeout(f"{getattr(fn, '__name__', fn)} did not return within {timeout:.1f} s") from None
        if not ok:
            raise value
        return value


class GuardedEnv:
    def __init__(self, factory: Callable[[], Environment], step_timeout_s: float, episode_timeout_s: float):
        self.factory = factory
        self.step_timeout_s, self.episode_timeout_s = step_timeout_s, episode_timeout_s
        self.restarts = 0
        self._start()

    def _start(self) -> None:
        self._caller = _Caller()
        self.env = self._caller.call(self.step_timeout_s * 4, self.factory)  # builds may be slow
        self.name = self.env.name
        self._deadline = float("inf")

    def restart(self) -> None:
        old, caller = self.env, self._caller
        try:
            caller.call(self.step_timeout_s, old.close)
        except BaseException:  # noqa: BLE001 - a broken simulator may not even close
            pass
        self.restarts += 1
        self._start()

    def reset(self, task, seed):
        self._deadline = time.monotonic() + self.episode_timeout_s
        return self._caller.call(self.step_timeout_s, self.env.reset, task, seed)

    def step(self, action):
        if time.monotonic() > self._deadline:
            raise SimulatorTimeout(f"episode exceeded {self.episode_timeout_s:.1f} s")
        return self._caller.call(self.step_timeout_s, self.env.step, action)

    def action_templates(self):
        return self.env.action_templates()

    def close(self) -> None:
        try:
            self._caller.call(self.step_timeout_s, self.env.close)
        except BaseException:  # noqa: BLE001
            pass
