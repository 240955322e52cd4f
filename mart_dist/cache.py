"""Shared caches: entries that several jobs build and read at once, on a local disk or shared storage.

An entry is a folder named by the hash of what it depends on (its identity), and it never changes
once published::

    <root>/<key>/               the published entry
    <root>/<key>/ENTRY.json     its commit marker, written last: the identity, who built it, every file's size
    <root>/.building/<key>/     the private folder its builder works in (an interrupted build resumes there)
    <root>/.locks/<key>.lock    the builder's lock; <key>.owner.json says who holds it, for those who wait

:func:`ensure` is the one way to get an entry. A published entry is checked (marker, identity,
sizes) and returned without a lock. Otherwise the caller takes the entry's lock, waiting (and
saying for whom) while another job builds it; finds it published then, or builds it in
``.building/<key>/`` and publishes it by one rename. A reader never sees a half-built entry, and
two jobs never build one entry at once on one filesystem.

Stale locks. The lock is ``filelock.FileLock``: flock(2), which the kernel drops when its holder
dies, SIGKILL included, so a dead builder leaves no lock behind (on a filesystem without flock,
filelock falls back to its marker-file lock). Where flock does not reach across nodes (some NFS
and FUSE mounts), ``MART_CACHE_LOCK=lease`` uses ``filelock.SoftFileLease`` instead: a marker
its holder renews every ``LEASE_S / 3`` seconds, taken over by a peer once it went ``LEASE_S``
unrenewed, or at once when its holder's process is gone on the same host. Either way the next
holder resumes the dead builder's ``.building/<key>/``: each step of a build (:mod:`.steps`) is
skipped when its own marker says it finished with the same identity.

Remote tier (``remote``: a pyarrow filesystem URI, s3://, gs://, file://). Object stores have no
atomic rename, so a local build is uploaded file by file with its ``ENTRY.json`` last, and a job
that misses locally downloads only an entry whose ``ENTRY.json`` is there, then checks every size
before it publishes the copy locally. Jobs on nodes without a common disk share no lock: two of
them may build the same entry (the same content: builds are deterministic), never a half one.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from .errors import CacheCorrupt, FolderBusy

__all__ = [  # CacheCorrupt and FolderBusy live in errors.py, with the other kinds
    "CacheCorrupt",
    "Entry",
    "FolderBusy",
    "check",
    "ensure",
    "entries",
    "holding",
    "publish",
    "published",
    "remove",
    "sole_writer",
]

MARKER = "ENTRY.json"
BUILDING, LOCKS, TRASH = ".building", ".locks", ".trash"
LEASE_S = 60.0  # MART_CACHE_LOCK=lease: a claim unrenewed this long is stale
WAIT_REPORT_S = 30.0  # a waiting job says so again this often


@dataclass(frozen=True)
class Entry:
    """One cache entry: ``root/key``, what it holds (for messages) and how to rebuild it.
    ``identity`` is what ``key`` hashes (checked on every read); ``legacy`` says whether a folder
    without ``ENTRY.json`` (left by an older version, published by rename) is complete."""

    root: Path
    key: str
    identity: dict
    what: str
    rebuild: str
    legacy: Callable[[Path], bool] | None = None

    @property
    def path(self) -> Path:
        return Path(self.root) / self.key

    @property
    def staging(self) -> Path:
        return Path(self.root) / BUILDING / self.key

    @property
    def lock_path(self) -> Path:
        return Path(self.root) / LOCKS / f"{self.key}.lock"

    @property
    def owner_path(self) -> Path:
        return Path(self.root) / LOCKS / f"{self.key}.owner.json"


def ensure(
    entry: Entry, build: Callable[[Path], None], log: Callable[[str], None] | None = None, remote: str | None = None
) -> Path:
    """The published entry: found, fetched from ``remote``, or built now by ``build(folder)``
    (which fills the private ``folder``; a rerun after a crash finds there what it left).
    ``log``: where waiting is reported (default: the terminal, past the job's quiet log)."""
    log = log or _terminal
    if published(entry):
        return entry.path
    with holding(entry, log) as free:
        if not free:
            return entry.path
        if remote is None or not _fetch(entry, remote, log):
            t0 = time.monotonic()
            build(entry.staging)
            publish(entry, time.monotonic() - t0)
            if remote is not None:
                _upload(entry, remote)
        else:
            publish(entry, 0.0)
    return entry.path


def published(entry: Entry) -> bool:
    """Whether the entry is there and whole (raises :class:`CacheCorrupt` when it is there, broken)."""
    path = entry.path
    if not (path / MARKER).exists():
        return path.is_dir() and entry.legacy is not None and entry.legacy(path)
    check(path, entry.identity, entry)
    return True


def check(path: Path, identity: dict | None = None, entry: Entry | None = None) -> dict:
    """The entry's marker, after checking that every file it lists is there with its size (and,
    given ``identity``, that the entry was built for it)."""
    rebuild = entry.rebuild if entry else "rerun the job that built it"
    what = f" ({entry.what})" if entry else ""

    def corrupt(why: str) -> CacheCorrupt:
        return CacheCorrupt(
            f"{path}: corrupt cache entry{what}: {why}. Nothing was read from it. Rebuild it: "
            f"`mart cache remove {path}`, then {rebuild}"
        )

    try:
        marker = json.loads((path / MARKER).read_text())
    except (OSError, ValueError) as e:
        raise corrupt(f"{MARKER} unreadable ({e})") from None
    if identity is not None and _canonical(marker.get("identity")) != _canonical(identity):
        raise corrupt(f"built for another identity than its key {path.name} names")
    for name, size in marker["files"].items():
        file = path / name
        if not file.is_file():
            raise corrupt(f"{name} is missing")
        if file.stat().st_size != size:
            raise corrupt(f"{name} holds {file.stat().st_size} bytes, its marker says {size}")
    return marker


def publish(entry: Entry, seconds: float) -> None:
    """The staging folder's marker (written last), then one rename onto the entry (lock held)."""
    staging = entry.staging
    files = {str(p.relative_to(staging)): p.stat().st_size for p in sorted(staging.rglob("*")) if p.is_file()}
    files.pop(MARKER, None)
    marker = {"identity": entry.identity, "what": entry.what, "files": files, "built_by": _me(), "seconds": round(seconds, 1)}
    _write_json(staging / MARKER, marker)
    if entry.path.exists():  # a legacy entry, or a copy whose marker was lost: moved aside, never deleted under a reader
        _discard(entry.path, entry.root)
    os.replace(staging, entry.path)


@contextmanager
def holding(entry: Entry, log: Callable[[str], None] | None = None, blocking: bool = True) -> Iterator[bool]:
    """The entry's lock, held for the block: True when the entry still has to be built, False when
    it got published meanwhile (or, ``blocking=False``, when another job holds the lock)."""
    log = log or _terminal
    lock = _lock(entry.lock_path)
    if not _acquire(lock, entry, log, blocking):
        yield False
        return
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(entry.owner_path, stop), daemon=True)
    try:
        _write_json(entry.owner_path, _me())
        beat.start()
        yield not published(entry)
    finally:
        stop.set()
        if beat.is_alive():
            beat.join()
        entry.owner_path.unlink(missing_ok=True)
        lock.release()


def _lock(path: Path):
    import filelock

    path.parent.mkdir(parents=True, exist_ok=True)
    if os.environ.get("MART_CACHE_LOCK", "flock") == "lease":
        return filelock.SoftFileLease(str(path), lease_duration=LEASE_S)
    return filelock.FileLock(str(path))


def _acquire(lock, entry: Entry, log: Callable[[str], None], blocking: bool) -> bool:
    """Take ``lock``; while another job holds it, say so (who, since when) every ``WAIT_REPORT_S``."""
    import filelock

    waited, t0 = False, time.monotonic()
    while True:
        try:
            lock.acquire(timeout=WAIT_REPORT_S if waited else 0)
            if waited:
                log(f"cache: {entry.what} {entry.key} is free after {time.monotonic() - t0:.0f} s of waiting")
            return True
        except filelock.Timeout:
            if not blocking:
                return False
            log(f"cache: waiting for {entry.what} {entry.key} ({entry.path}): {describe_owner(entry.owner_path)}")
            waited = True


def describe_owner(owner_path: Path) -> str:
    """Who builds an entry, as a waiting job reports it (a holder writes its file just after it
    takes the lock: a waiter that comes in between gives it a moment)."""
    for attempt in range(10):
        try:
            owner = json.loads(owner_path.read_text())
            break
        except (OSError, ValueError):
            if attempt == 9:
                return "another job holds its lock"
            time.sleep(0.2)
    beat = time.time() - owner.get("heartbeat", owner["since"])
    who = f"pid {owner['pid']} on {owner['host']} ({owner['command']})"
    return f"being built by {who} since {owner['started']}, last heartbeat {beat:.0f} s ago"


def _heartbeat(owner_path: Path, stop: threading.Event) -> None:
    while not stop.wait(10.0):
        try:
            owner = json.loads(owner_path.read_text())
            _write_json(owner_path, {**owner, "heartbeat": time.time()})
        except (OSError, ValueError):
            return


def _terminal(message: str) -> None:
    """On the terminal, and in the job's log when the job sends its output there."""
    from .console import say, terminal

    say(message)
    if terminal(err=False) is not sys.stdout:
        print(message, flush=True)


def _me() -> dict:
    now = time.time()
    started = datetime.fromtimestamp(now, timezone.utc).isoformat(timespec="seconds")
    command = " ".join(["mart" if sys.argv[0].endswith(("mart", "__main__.py")) else Path(sys.argv[0]).name, *sys.argv[1:]])
    return {"host": socket.gethostname(), "pid": os.getpid(), "command": command[:200], "since": now, "started": started}


def _write_json(path: Path, value: dict) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(value, indent=2, default=str))
    os.replace(tmp, path)


def _canonical(value) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _discard(path: Path, root: Path) -> None:
    """Move ``path`` out of the cache's namespace (one rename), then delete it: a job that still
    reads its files keeps them open (POSIX), and no job can find it by name any more."""
    trash = Path(root) / TRASH / f"{path.name}-{uuid.uuid4().hex[:8]}"
    trash.parent.mkdir(parents=True, exist_ok=True)
    os.replace(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


def remove(path: Path, log: Callable[[str], None] | None = None) -> None:
    """``mart cache remove``: the entry at ``path`` taken out of its cache, under its lock (a job
    building it finishes first); the next job that needs it builds it again."""
    log = log or _terminal
    path = Path(path).resolve()
    entry = Entry(path.parent, path.name, {}, "cache entry", "")
    if not (path / MARKER).exists() and not path.is_dir():
        raise FileNotFoundError(f"{path}: no cache entry there")
    with _held(entry, log):
        _discard(path, path.parent)
        shutil.rmtree(entry.staging, ignore_errors=True)
    log(f"removed {path}")


@contextmanager
def _held(entry: Entry, log: Callable[[str], None]) -> Iterator[None]:
    lock = _lock(entry.lock_path)
    _acquire(lock, entry, log, blocking=True)
    try:
        yield
    finally:
        lock.release()


@contextmanager
def sole_writer(folder: Path, what: str) -> Iterator[None]:
    """Hold ``folder``'s own lock (``<folder>/.lock``) while the block runs: a second job in the
    same folder stops at once with :class:`FolderBusy` naming the first (their outputs would mix)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock, owner = _lock(folder / ".lock"), folder / ".lock.owner.json"
    import filelock

    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        raise FolderBusy(
            f"{folder}: another {what} is running in this folder ({describe_owner(owner).removeprefix('being built by ')}); "
            f"wait for it to finish, or give this one another output_dir"
        ) from None
    try:
        _write_json(owner, _me())
        yield
    finally:
        owner.unlink(missing_ok=True)
        lock.release()


def entries(root: Path) -> Iterator[tuple[Path, dict | None]]:
    """Every published entry under ``root`` (any depth) with its marker."""
    for marker in sorted(Path(root).rglob(MARKER)):
        if not {BUILDING, TRASH} & set(marker.relative_to(root).parts):
            yield marker.parent, json.loads(marker.read_text())


def _fetch(entry: Entry, remote: str, log: Callable[[str], None]) -> bool:
    """``remote``'s copy of the entry into the staging folder, when its marker is there."""
    from . import storage

    uri = _remote_uri(entry, remote)
    if not storage.exists(uri, MARKER):
        return False
    shutil.rmtree(entry.staging, ignore_errors=True)
    storage.download(uri, entry.staging)
    marker = check(entry.staging, entry.identity, entry)
    (entry.staging / MARKER).unlink()  # publish writes it again, last
    log(f"cache: {entry.what} {entry.key} fetched from {uri} ({len(marker['files'])} files)")
    return True


def _upload(entry: Entry, remote: str) -> None:
    """The entry's files to ``remote``, its marker last (object stores have no rename)."""
    import pyarrow.fs as pafs

    from . import storage

    uri = _remote_uri(entry, remote)
    fs, root = storage._resolve(uri)
    for file in sorted(entry.path.rglob("*")):
        if file.is_file() and file.name != MARKER:
            target = f"{root}/{file.relative_to(entry.path).as_posix()}"
            fs.create_dir(target.rsplit("/", 1)[0], recursive=True)
            pafs.copy_files(str(file), target, destination_filesystem=fs)
    pafs.copy_files(str(entry.path / MARKER), f"{root}/{MARKER}", destination_filesystem=fs)


def _remote_uri(entry: Entry, remote: str) -> str:
    return f"{remote.rstrip('/')}/{Path(entry.root).name}/{entry.key}"
