"""What the user sees: progress bars and stage lines on the terminal; everything else (the
workers' output Ray forwards, Ray Train's per-report lines, library logging, and what Ray's C++
core prints on the process's own file descriptors) goes to a log file under the run folder,
unless ``--verbose``.

Progress bars are made with :func:`progress` and stage lines printed with :func:`say`; both
write to the terminal whether or not :func:`quiet` has moved stdout and stderr to the file.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

_TERMINAL: list[tuple] = []  # (stdout, stderr, log file) of each quiet block (innermost last)


def terminal(err: bool = True):
    if not _TERMINAL:
        return sys.stderr if err else sys.stdout
    return _TERMINAL[-1][1 if err else 0]


def progress(iterable=None, **kwargs: Any) -> tqdm:
    """A tqdm bar on the terminal's stderr."""
    return tqdm(iterable, file=terminal(), dynamic_ncols=True, **kwargs)


def note(message: str) -> None:
    """A line on the terminal's stderr above the progress bars (which stay whole)."""
    tqdm.write(message, file=terminal())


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
        _TERMINAL.append((*saved, f))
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
            f.release_fds()


def capture_native_output() -> None:
    """Inside :func:`quiet`, also point file descriptors 1 and 2 at the log file, so that what
    native code and child processes print (Ray's C++ core, the raylet it starts) lands there too.
    Called when Ray starts, not by :func:`quiet` itself: a job that stops at its input checks
    should leave no log file behind. The terminal's streams move to copies of the descriptors."""
    if not _TERMINAL or _TERMINAL[-1][2].saved_fds:
        return
    out, err, f = _TERMINAL[-1]
    _flush(out, err)
    f.saved_fds = {fd: os.dup(fd) for fd in (1, 2)}
    _TERMINAL[-1] = (_on_saved_fd(out, f), _on_saved_fd(err, f), f)
    for fd in (1, 2):
        os.dup2(f.fileno(), fd)


def _flush(*streams) -> None:
    """``streams`` and the process's own stdout and stderr, before a descriptor changes hands."""
    for stream in (*streams, sys.__stdout__, sys.__stderr__):
        if stream is not None:
            stream.flush()


def _on_saved_fd(stream, f: _LazyFile):
    """``stream`` itself, or a new stream on the saved copy of the descriptor it writes to."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # an in-memory stream (pytest's capsys)
        return stream
    if fd not in f.saved_fds:
        return stream
    copy = os.fdopen(os.dup(f.saved_fds[fd]), "w", buffering=1, encoding=getattr(stream, "encoding", None))
    f.terminal_copies.append(copy)
    return copy


class _LazyFile:
    """A log file opened (with its folder) on the first write: a job that stops at its input
    checks leaves no folder behind."""

    def __init__(self, path: Path):
        self.path, self._f = path, None
        self.saved_fds: dict[int, int] = {}  # fd -> a copy of what it was, while captured
        self.terminal_copies: list = []  # the terminal's streams on those copies

    def release_fds(self) -> None:
        """Give file descriptors 1 and 2 back what they had before :func:`capture_native_output`."""
        _flush(*self.terminal_copies)
        for fd, copy in self.saved_fds.items():
            os.dup2(copy, fd)
            os.close(copy)
        for stream in self.terminal_copies:
            stream.close()
        self.saved_fds, self.terminal_copies = {}, []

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
