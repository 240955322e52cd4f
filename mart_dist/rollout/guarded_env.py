"""An environment behind per-call and per-episode timeouts, restartable in place.

On the main thread (where a Ray actor runs its methods) a call is bounded by a real-time
interval timer: SIGALRM interrupts it, blocking I/O and sleeps included, at the cost of two
system calls per step. Elsewhere (or without SIGALRM) each call runs on a daemon thread owned by
the current simulator and a late call is abandoned with it; that costs a thread hand-off per
step. Either way a timeout raises :class:`SimulatorTimeout`, and ``restart()`` builds a fresh
simulator.

Timeouts: building the simulator and the first ``reset`` after each (re)start (where a backend
such as ai2thor starts its server) get ``start_timeout_s``, the backend's declared start time;
every later call gets ``step_timeout_s``, and an episode as a whole ``episode_timeout_s``.
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

from ..envs.base import Environment
from ..errors import SimulatorError

REPEAT_S = 1.0  # after its deadline the alarm fires again every this many seconds


class SimulatorTimeout(SimulatorError):
    """A simulator call or episode ran past its time limit."""


def _describe(fn: Callable) -> str:
    return getattr(fn, "__name__", repr(fn))


class _ThreadCaller:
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
            raise SimulatorTimeout(f"{_describe(fn)} did not return within {timeout:.1f} s") from None
        if not ok:
            raise value
        return value


class _AlarmCaller:
    def __init__(self) -> None:
        signal.signal(signal.SIGALRM, self._on_alarm)
        self._what = ""

    def _on_alarm(self, signum, frame):
        raise SimulatorTimeout(self._what)

    def call(self, timeout: float, fn: Callable, *args: Any) -> Any:
        self._what = f"{_describe(fn)} did not return within {timeout:.1f} s"
        # the alarm repeats until the call returns: an exception raised where Python drops it (a
        # __del__ or a GC callback, as a planner growing its memory runs them) would else be lost
        signal.setitimer(signal.ITIMER_REAL, timeout, REPEAT_S)
        try:
            return fn(*args)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)


def _use_alarm() -> bool:
    return hasattr(signal, "SIGALRM") and threading.current_thread() is threading.main_thread()


def time_limited(timeout: float, fn: Callable, *args: Any) -> Any:
    """``fn(*args)``, or :class:`SimulatorTimeout` after ``timeout`` seconds (the interval timer
    on the main thread; elsewhere a daemon thread, abandoned when late)."""
    return (_AlarmCaller() if _use_alarm() else _ThreadCaller()).call(timeout, fn, *args)


class GuardedEnv:
    def __init__(
        self,
        factory: Callable[[], Environment],
        step_timeout_s: float,
        episode_timeout_s: float,
        start_timeout_s: float | None = None,
    ):
        self.factory = factory
        self.step_timeout_s, self.episode_timeout_s = step_timeout_s, episode_timeout_s
        self.start_timeout_s = max(start_timeout_s or step_timeout_s, step_timeout_s)
        self.restarts = 0
        self.mode = "alarm" if _use_alarm() else "thread"
        self._start()

    def _start(self) -> None:
        self._caller = _AlarmCaller() if self.mode == "alarm" else _ThreadCaller()
        self.env = self._caller.call(self.start_timeout_s, self.factory)
        self.name = self.env.name
        self._deadline = float("inf")
        self._started = False  # the first reset may start the simulator's server

    def restart(self) -> None:
        try:
            self._caller.call(self.step_timeout_s, self.env.close)
        except BaseException:  # noqa: BLE001 - a broken simulator may not even close
            pass
        self.restarts += 1
        self._start()

    def reset(self, task, seed):
        timeout = self.step_timeout_s if self._started else self.start_timeout_s
        obs = self._caller.call(timeout, self.env.reset, task, seed)
        self._started = True
        self._deadline = time.monotonic() + self.episode_timeout_s
        return obs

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
