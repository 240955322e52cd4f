"""Stage 1's query speed: today's memory index against the aggregated-kernel inverted file, back to back.

    python bench/stage1_speed.py STORE OUT [--sizes 20000,100000,1000000] [--queries 160]

``STORE`` is a view store of ``bench/stage1_scale.py`` (``OUT/store_float16/``: the test memory,
then the distractors, embedded by the shipped encoder). The first ``--queries`` trajectories'
start panoramas (their first 4 views x 9 regions) are the queries, each excluding its own
trajectory. A size beyond the store repeats its trajectories under new ids: the same views, so
a word's postings grow as a memory of such trajectories would.

For each size, one query at a time:

* ``index``: today's path. :class:`MemoryIndex` with :class:`IndexConfig`'s defaults (4 k-means
  centroids a trajectory, scanned exactly below 50,000 trajectories, FAISS IVF-PQ above), its
  shortlist of 256, then the late interaction over the shortlist's stored views, as the Scene
  encoder retriever re-scores it. ``evaluate`` embeds a shortlisted trajectory's views on first
  use, which is not counted here: this is the path's best case.
* ``asmk``: :class:`InvertedFile` (256 words, alpha 3, float16 residuals) scoring every
  trajectory of the memory exactly;
* ``asmk_binary``: the same over binarised residuals.

``--skip`` leaves a method out at a size (``asmk@1000000``: float16 residuals of 10^6
trajectories are about 8.6 GB, twice that while the postings are sorted). Prints each size's
build seconds, queries/s, p50 and p99 in ms and bytes per trajectory; writes
``OUT/stage1_speed.json``. Time it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SHORTLIST = 256  # evaluate's stage1_candidates
PANORAMA = 36  # a start panorama's descriptors: 4 views x 3 x 3 regions
WORDS = 256  # the kernel chosen on validation (docs/experiments/stage1_asmk.md)


def _load(store: Path, n: int) -> tuple[list[str], list[np.ndarray]]:
    """The store's first ``n`` trajectories: ids and float16 view sets."""
    from mart_dist.retrieval.stage1.view_store import chunks

    ids, sets = [], []
    for c in chunks(store):
        ids += c.ids
        sets += [s.numpy().astype(np.float16) for s in c.sets]
        if len(ids) >= n:
            break
    return ids[:n], sets[:n]


def _replica(ids: list[str], j: int) -> tuple[str, int]:
    """Trajectory ``j`` of a grown memory: its id and its base trajectory's row."""
    base = j % len(ids)
    return (ids[base] if j < len(ids) else f"{ids[base]}~{j // len(ids)}"), base


def _timed(search, queries: list[np.ndarray], own: list[str]) -> dict:
    search(queries[0], own[0])  # warm: lazy sorting, FAISS threads
    ms = []
    t0 = time.perf_counter()
    for q, o in zip(queries, own):
        t = time.perf_counter()
        search(q, o)
        ms.append(1000 * (time.perf_counter() - t))
    total = time.perf_counter() - t0
    return {
        "queries_per_s": round(len(queries) / total, 2),
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p99_ms": round(float(np.percentile(ms, 99)), 2),
    }


class _Index:
    """Today's memory index, grown size by size, with the retriever's exact re-scoring."""

    def __init__(self, ids, sets):
        import torch

        from mart_dist.config import IndexConfig
        from mart_dist.retrieval.stage1.index import MemoryIndex, summarise

        self.ids, self.index = ids, MemoryIndex(sets[0].shape[1], IndexConfig())
        self.sets = [torch.from_numpy(s.astype(np.float32)) for s in sets]  # the retriever's cache: its best case
        self.row = {i: b for b, i in enumerate(ids)}
        m = self.index.settings.per_trajectory
        self.centroids = np.stack([summarise(s.numpy(), m) for s in self.sets])

    def grow(self, n: int) -> None:
        rows = [_replica(self.ids, j) for j in range(len(self.index), n)]
        entries = [{"traj_id": i, "task_id": i, "scene_id": i, "split": "test"} for i, _ in rows]
        self.index.add(entries, self.centroids[[b for _, b in rows]])

    def search(self, q: np.ndarray, own: str) -> list:
        import torch

        from mart_dist.retrieval.stage1.encoder import set_scores

        short = [i for i, _ in self.index.search(q, SHORTLIST, {own})]
        sets = [self.sets[self.row[i.split("~")[0]]] for i in short]
        return list(zip(short, set_scores(torch.from_numpy(q), sets)))

    def bytes_per_trajectory(self) -> float:
        import faiss

        if self.index.mode == "exact":
            return self.index.centroids.nbytes / len(self.index)
        return (faiss.serialize_index(self.index.faiss).nbytes + self.index.codes.nbytes) / len(self.index)


class _Kernel:
    """The inverted file, grown size by size; a repeated trajectory reuses its base's aggregates."""

    def __init__(self, ids, sets, codebook, binary: bool):
        from mart_dist.retrieval.stage1.asmk import InvertedFile, KernelSettings, aggregate

        self.ids = ids
        self.ivf = InvertedFile(codebook, KernelSettings(words=len(codebook), binary=binary))
        self.aggregated = [aggregate(s.astype(np.float32), codebook) for s in sets]

    def grow(self, n: int) -> None:
        rows = [_replica(self.ids, j) for j in range(len(self.ivf.groups), n)]
        self.ivf.add_aggregated([i for i, _ in rows], [self.aggregated[b] for _, b in rows])

    def search(self, q: np.ndarray, own: str) -> list:
        return self.ivf.search(q, SHORTLIST, {own})

    def bytes_per_trajectory(self) -> float:
        return self.ivf.bytes_per_group()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("store", type=Path, help="a view store of bench/stage1_scale.py")
    p.add_argument("out", type=Path)
    p.add_argument("--sizes", default="20000,100000,1000000", help="memory sizes (trajectories)")
    p.add_argument("--queries", type=int, default=160, help="queries: the store's first trajectories' start panoramas")
    p.add_argument("--base", type=int, default=20160, help="trajectories read from the store (the rest repeat them)")
    p.add_argument("--skip", default="asmk@1000000", help="method@size pairs left out, comma-separated")
    a = p.parse_args()
    if not (a.store / "store.json").exists():
        print(f"error: {a.store}: no view store (build it with bench/stage1_scale.py)", file=sys.stderr)
        return 2
    from mart_dist.retrieval.stage1.asmk import Codebook

    sizes = sorted(int(s) for s in a.sizes.split(","))
    skip = {x for x in a.skip.split(",") if x}
    ids, sets = _load(a.store, a.base)
    queries = [s[:PANORAMA].astype(np.float32) for s in sets[: a.queries]]
    own = ids[: a.queries]
    t0 = time.perf_counter()
    sample = np.concatenate([s[::7] for s in sets]).astype(np.float32)
    codebook = Codebook.train(sample[:: max(1, len(sample) // (64 * WORDS))], WORDS)
    report = {"store": str(a.store), "base": len(ids), "queries": len(queries), "codebook_s": round(time.perf_counter() - t0, 1)}
    methods = {
        "index": _Index(ids, sets),
        "asmk": _Kernel(ids, sets, codebook, False),
        "asmk_binary": _Kernel(ids, sets, codebook, True),
    }
    for n in sizes:
        row = report.setdefault(str(n), {})
        for name, m in methods.items():
            if f"{name}@{n}" in skip:
                continue
            t0 = time.perf_counter()
            m.grow(n)
            m.search(queries[0], own[0])  # the lazy rebuild counts as build
            row[name] = {
                "build_s": round(time.perf_counter() - t0, 1),
                **_timed(m.search, queries, own),
                "bytes_per_trajectory": round(m.bytes_per_trajectory()),
            }
            print(json.dumps({n: {name: row[name]}}), flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "stage1_speed.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
