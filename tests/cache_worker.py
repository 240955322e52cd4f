"""A job that needs one cache entry (tests/test_cache.py runs several at once, and kills some).

    python tests/cache_worker.py ROOT KEY SECONDS

builds ``ROOT/KEY`` through :func:`mart_dist.cache.ensure`: the build writes ``part-1`` into its
private folder, sleeps SECONDS, writes ``part-2`` (keeping a ``part-1`` it finds: a resumed build),
and appends one line to ``ROOT/builds.log``. It prints ``ready`` once it holds the lock or found
the entry, and the entry's path at the end.
"""

import sys
import time
from pathlib import Path

from mart_dist import cache


def main(root: str, key: str, seconds: str) -> None:
    entry = cache.Entry(Path(root), key, {"key": key}, "test entry", "rerun the test")

    def build(folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        resumed = (folder / "part-1").exists()
        if not resumed:
            (folder / "part-1").write_text("one")
        print("ready", flush=True)
        time.sleep(float(seconds))
        (folder / "part-2").write_text("two")
        with open(Path(root) / "builds.log", "a") as log:
            log.write(f"{'resumed' if resumed else 'built'}\n")

    path = cache.ensure(entry, build, log=lambda m: print(m, flush=True))
    print(f"ready\n{path}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
