"""Where a job's wall time goes: named phases, summed over the job.

``with phase("probe"):`` adds the block's wall time to the phase ``probe``. A phase opened inside
another is named under it (``probe/actor start-up``), so the top-level phases never overlap and a
stage's time that no top-level phase holds is its ``other``. ``add`` records a duration measured
elsewhere (for example the training epochs, timed inside Ray Train's workers).

The pipeline takes each stage's phases (:func:`take`) into ``stages/<stage>.json`` and into its
MLflow run as ``phase_seconds.<stage>.<phase>``; ``bench/pipeline_profile.py`` prints the table.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

_totals: dict[str, float] = {}
_open: list[str] = []


@contextmanager
def phase(name: str) -> Iterator[None]:
    _open.append(name)
    key, t0 = "/".join(_open), time.perf_counter()
    try:
        yield
    finally:
        _open.pop()
        _totals[key] = _totals.get(key, 0.0) + time.perf_counter() - t0


def add(name: str, seconds: float) -> None:
    key = "/".join([*_open, name])
    _totals[key] = _totals.get(key, 0.0) + seconds


def take() -> dict[str, float]:
    """The phases recorded since the last call (and forget them)."""
    out = dict(_totals)
    _totals.clear()
    return out
