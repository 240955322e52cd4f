"""What the user sees: progress bars and stage lines on the terminal; everything else (the
workers' output Ray forwards, Ray Train's per-report lines, library logging) goes to a log
file under the run folder, unless ``--verbose``.

Progress bars are made with :func:`progress` and stage lines printed with :func:`say`; both
write to the terminal whether or not :func:`quiet` has moved stdout and stderr to the file.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

_TERMINAL: list[tuple] = []  # (stdout, stderr) of the terminal while quiet (innermost last)


def terminal(err: bool = True):
    if not _TERMINAL:
        return sys.stderr if err else sys.stdout
    return _TERMINAL[-1][1 if err else 0]


def progress(iterable=None, **kwargs: Any) -> tqdm:
    """A tqdm bar on the terminal's stderr."""
    return tqdm(iterable, file=terminal(), dynamic_ncols=True, **kwargs)


def say(message: str = "") -> None:
    """A line on the terminal's stdout (stage lines, results)."""
    print(message, file=terminal(err=False), flush=True)


@contextmanager
def quiet(log_file: Path | None, verbose: bool = False) -> Iterator[Path | None]:
    """Send stdout, stderr and the stream handlers of logging to ``log_file`` (appended) while
    the block runs; progress bars and :func:`say` still reach the terminal."""
    if verbose or log_file is None:
        yield None
        return
    with _LazyFile(log_file) as f:
        saved = sys.stdout, sys.stderr
        handlers = _stream_handlers(saved)
        _TERMINAL.append(saved)
        sys.stdout = sys.stderr = f
        for h in handlers:
            h.setStream(f)
        try:
            yield log_file
        finally:
            sys.stdout, sys.stderr = saved
            for h in handlers:
                h.setStream(saved[1])
            _TERMINAL.pop()


class _LazyFile:
    """A log file opened (with its folder) on the first write: a job that stops at its input
    checks leaves no folder behind."""

    def __init__(self, path: Path):
        self.path, self._f = path, None

    def _open(self):
        if self._f is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a", buffering=1)  # noqa: SIM115 - closed by __exit__
        return self._f

    def write(self, text: str) -> int:
        return self._open().write(text) if text else 0

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def fileno(self) -> int:
        return self._open().fileno()

    def isatty(self) -> bool:
        return False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self._f is not None:
            self._f.close()


def _stream_handlers(streams) -> list[logging.StreamHandler]:
    loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger))]
    targets = {id(s) for s in (*streams, sys.__stdout__, sys.__stderr__)}
    return [h for lg in loggers for h in lg.handlers if type(h) is logging.StreamHandler and id(h.stream) in targets]
