"""The shared-cache helper (mart_dist/cache.py): one build however many jobs ask at once, a dead
builder's lock and half-entry never in the way, a corrupt entry named, the remote tier."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mart_dist import cache
from mart_dist.cli import main

WORKER = Path(__file__).with_name("cache_worker.py")


def _worker(root: Path, key: str, seconds: float, lock: str = "flock") -> subprocess.Popen:
    env = {**os.environ, "MART_CACHE_LOCK": lock}
    return subprocess.Popen(
        [sys.executable, str(WORKER), str(root), key, str(seconds)], stdout=subprocess.PIPE, text=True, env=env
    )


def _entry(root: Path, key: str = "k1", identity: dict | None = None) -> cache.Entry:
    return cache.Entry(root, key, identity or {"key": key}, "test entry", "rerun the test")


def _fill(folder: Path) -> None:
    (folder / "sub").mkdir(parents=True, exist_ok=True)
    (folder / "a.txt").write_text("alpha")
    (folder / "sub" / "b.bin").write_bytes(b"\0" * 1000)


def test_an_entry_is_built_once_in_private_and_published_with_its_marker(tmp_path):
    builds = []

    def build(folder):
        assert folder == tmp_path / cache.BUILDING / "k1" and not (tmp_path / "k1").exists()  # readers see nothing yet
        builds.append(folder)
        _fill(folder)

    entry = _entry(tmp_path)
    assert cache.ensure(entry, build) == tmp_path / "k1" == cache.ensure(entry, build)
    assert len(builds) == 1 and not entry.staging.exists()
    marker = json.loads((tmp_path / "k1" / cache.MARKER).read_text())
    assert marker["files"] == {"a.txt": 5, "sub/b.bin": 1000} and marker["identity"] == {"key": "k1"}
    assert marker["built_by"]["pid"] == os.getpid()


@pytest.mark.parametrize("lock", ["flock", "lease"])
def test_three_jobs_at_once_build_an_entry_once_and_the_waiters_say_for_whom(tmp_path, lock):
    jobs = [_worker(tmp_path, "shared", 3, lock) for _ in range(3)]
    outs = [j.communicate(timeout=120)[0] for j in jobs]
    assert [j.returncode for j in jobs] == [0, 0, 0], outs
    assert (tmp_path / "builds.log").read_text() == "built\n"
    assert all(o.strip().endswith(str(tmp_path / "shared")) for o in outs)
    waits = [line for o in outs for line in o.splitlines() if line.startswith("cache: waiting for test entry shared")]
    assert waits and all("being built by pid" in w and "cache_worker.py" in w for w in waits), outs


@pytest.mark.parametrize("lock", ["flock", "lease"])
def test_a_builder_killed_mid_build_leaves_no_lock_and_its_waiter_resumes_the_build(tmp_path, lock):
    first = _worker(tmp_path, "shared", 60, lock)
    assert first.stdout.readline().strip() == "ready"  # it holds the lock, half-way through its build
    waiter = _worker(tmp_path, "shared", 0.5, lock)
    time.sleep(1.5)
    assert not (tmp_path / "shared").exists()  # nothing published: a reader sees no half-entry
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    t0 = time.monotonic()
    out = waiter.communicate(timeout=120)[0]
    assert waiter.returncode == 0, out
    assert time.monotonic() - t0 < 30  # the dead holder's lock was no obstacle (a lease: its pid is gone here)
    assert "cache: waiting for test entry shared" in out
    assert (tmp_path / "builds.log").read_text() == "resumed\n"  # it found part-1 of the dead build
    assert sorted(json.loads((tmp_path / "shared" / cache.MARKER).read_text())["files"]) == ["part-1", "part-2"]


def test_a_truncated_or_missing_file_or_another_identity_is_a_corrupt_entry_named_with_its_rebuild(tmp_path, capsys):
    entry = _entry(tmp_path)
    cache.ensure(entry, _fill)
    shard = tmp_path / "k1" / "sub" / "b.bin"
    shard.write_bytes(b"\0" * 10)
    with pytest.raises(cache.CacheCorrupt) as e:
        cache.ensure(entry, lambda f: pytest.fail("a corrupt entry is not silently rebuilt under its readers"))
    message = str(e.value)
    assert "corrupt cache entry (test entry): sub/b.bin holds 10 bytes, its marker says 1000" in message
    assert f"`mart cache remove {tmp_path / 'k1'}`, then rerun the test" in message
    assert main(["cache", "verify", str(tmp_path)]) == 1 and "CORRUPT" in capsys.readouterr().out
    shard.unlink()
    with pytest.raises(cache.CacheCorrupt, match="sub/b.bin is missing"):
        cache.published(entry)
    with pytest.raises(cache.CacheCorrupt, match="built for another identity"):
        cache.published(_entry(tmp_path, identity={"key": "other"}))
    assert main(["cache", "remove", str(tmp_path / "k1")]) == 0  # then the next job rebuilds it
    assert not (tmp_path / "k1").exists() and not list((tmp_path / cache.TRASH).iterdir())
    cache.ensure(entry, _fill)
    assert main(["cache", "verify", str(tmp_path)]) == 0
    assert main(["cache", "remove", str(tmp_path / "nothing")]) == 2


def test_a_legacy_entry_is_read_and_a_half_built_legacy_folder_is_replaced(tmp_path):
    done = tmp_path / "old"
    done.mkdir()
    (done / "weights").write_text("w")
    legacy = cache.Entry(tmp_path, "old", {}, "test entry", "", legacy=lambda p: (p / "weights").exists())
    assert cache.ensure(legacy, lambda f: pytest.fail("a complete legacy entry is read as it is")) == done
    half = tmp_path / "half"
    half.mkdir()
    (half / "junk").write_text("j")
    entry = cache.Entry(tmp_path, "half", {}, "test entry", "", legacy=lambda p: (p / "weights").exists())
    cache.ensure(entry, lambda f: (f.mkdir(parents=True), (f / "weights").write_text("w")))
    assert sorted(p.name for p in half.iterdir()) == [cache.MARKER, "weights"]


def test_the_remote_tier_uploads_its_marker_last_and_a_node_without_it_fetches_only_whole_entries(tmp_path):
    remote = (tmp_path / "bucket").as_uri()
    cache.ensure(_entry(tmp_path / "node1"), _fill, remote=remote)
    uploaded = tmp_path / "bucket" / "node1" / "k1"
    assert (uploaded / cache.MARKER).exists() and (uploaded / "sub" / "b.bin").stat().st_size == 1000
    # another node, its own disk: the same root name, nothing built
    (tmp_path / "node2").mkdir()
    other = tmp_path / "node2" / "x"
    got = cache.ensure(_entry(other.parent / "node1"), lambda f: pytest.fail("fetched, not built"), remote=remote)
    assert (got / "sub" / "b.bin").read_bytes() == b"\0" * 1000 and cache.published(_entry(other.parent / "node1"))
    # an upload cut off before its marker is not an entry: the next node builds its own
    (uploaded / cache.MARKER).unlink()
    built = []
    cache.ensure(_entry(tmp_path / "node3" / "node1"), lambda f: (built.append(f), _fill(f)), remote=remote)
    assert built and (uploaded / cache.MARKER).exists()


def test_a_second_job_in_the_same_output_folder_stops_naming_the_first(tmp_path):
    from mart_dist.errors import FolderBusy
    from mart_dist.jobs.pipeline import remove_output

    holder = subprocess.Popen(
        [sys.executable, "-c", f"from mart_dist import cache\nwith cache.sole_writer({str(tmp_path)!r}, 'pipeline'):\n"
         "    print('held', flush=True)\n    input()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderBusy, match=rf"another pipeline is running in this folder \(pid {holder.pid} on "):
            with cache.sole_writer(tmp_path, "pipeline"):
                pass
        with pytest.raises(FolderBusy):  # --fresh deletes nothing under it
            remove_output(tmp_path)
        assert tmp_path.exists()
    finally:
        holder.communicate("\n")
    with cache.sole_writer(tmp_path, "pipeline"):  # free once its holder is done
        pass
