"""The memory index: stage 1's candidate generation over a memory of any size.

Stage 1 scores a query by late interaction over views (:mod:`.encoder`): every view of o_1
against every view of a trajectory, about 44 views of 64 floats (11 KB) per trajectory. That is
too much to keep, or to scan, for 10^6 trajectories. The index keeps a few vectors per trajectory
instead: the ``per_trajectory`` centroids of a k-means over its views (:func:`summarise`). A single
pooled vector (the mean of the views) was measured first and loses the scene: on the default test
memory its top-1 same-scene rate is 0.29 against late interaction's 0.82 (docs/experiments/memory_index_scale.md).

A query's score for a trajectory is late interaction over the centroids::

    s~(q, r) = 1/|q| * sum_{a in q} max_j <e_a, c_rj>

and :meth:`MemoryIndex.search` returns the ``k`` best trajectories by it. Below ``exact_below``
trajectories the centroids are kept as float32 and scanned exactly. Above it they live in a
FAISS index (``factory``, e.g. IVF with 4-bit scalar quantisation): each query view asks it for
its ``fanout`` nearest centroids, and a trajectory that a view did not reach is given that
view's last returned similarity, an upper bound of what the view would have found (as
ColBERTv2's candidate generation does). With ``query_vectors`` the first pass asks with that
many k-means centroids of the query's vectors instead, each weighted by the share of vectors
nearest it: a query of 4 views x 9 regions costs 36 FAISS searches without it. With
``rescore``, the ``rescore`` best trajectories by s~ are then scored again by the same late
interaction over their own centroids, decoded from compact codes kept beside FAISS
(``rescore_codes``, e.g. 4-bit scalar quantisation): the floor is an upper bound, so partly
reached trajectories crowd the top of s~, and this second pass puts each of them back where its
centroids say (as PLAID's second stage does). The retriever then re-scores the candidates with
the full late interaction, so the index decides only which trajectories are looked at.

Entries carry the trajectory id, its task, scene and split; ids are unique. :meth:`add` appends
without a rebuild (an exact index that grows past ``exact_below`` is moved to FAISS then), and
:meth:`remove` drops trajectories, e.g. a deleted home's. On disk (:meth:`save`) an index is a
directory: ``index.json``, ``entries.parquet`` and, above the threshold, ``centroids.faiss`` (and
with ``rescore``, ``codes.npy`` and the codes' quantiser ``coder.faiss``).
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa

from ... import schemas
from ...config import IndexConfig
from ...errors import InputError

META_FILE, ENTRIES_FILE, FAISS_FILE = "index.json", "entries.parquet", "centroids.faiss"
CODES_FILE, CODER_FILE = "codes.npy", "coder.faiss"
ENTRY_FIELDS = ("traj_id", "task_id", "scene_id", "split")


def summarise(views: np.ndarray, m: int, iterations: int = 10) -> np.ndarray:
    """(n, D) unit view vectors -> (m, D) unit centroids of a spherical k-means, seeded with the
    views farthest from each other (deterministic). Fewer than ``m`` views: each view is kept,
    the first repeated to fill (a repeat changes no max)."""
    views = np.asarray(views, dtype=np.float32)
    if len(views) <= m:
        return np.concatenate([views, np.repeat(views[:1], m - len(views), axis=0)])
    chosen = [0]
    for _ in range(m - 1):  # farthest-point seeding
        chosen.append(int(np.argmin((views @ views[chosen].T).max(1))))
    c = views[chosen].copy()
    for _ in range(iterations):
        assign = (views @ c.T).argmax(1)
        for j in range(m):
            if (assign == j).any():
                c[j] = views[assign == j].mean(0)
        c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
    return c


def late_interaction_scores(query: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """(nq, D) query views, (n, m, D) centroids -> (n,) mean over query views of the best centroid."""
    n, m, d = centroids.shape
    return (centroids.reshape(n * m, d) @ query.T).reshape(n, m, len(query)).max(1).mean(-1)  # one BLAS product


def summarise_query(query: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(nq, D) query vectors -> the first pass's probe vectors and their weights (summing to 1):
    the vectors themselves, 1/nq each, or with ``m`` (0 < m < nq) the :func:`summarise` centroids,
    each weighted by the share of vectors nearest it (s~ then approximates the mean of best matches)."""
    if not m or len(query) <= m:
        return query, np.full(len(query), 1 / len(query), dtype=np.float32)
    c = summarise(query, m, iterations=4)  # the first pass only: the second and the retriever score the query whole
    share = np.bincount((query @ c.T).argmax(1), minlength=m) / len(query)
    return c, share.astype(np.float32)


class MemoryIndex:
    """Trajectories' centroids with their entries; exact below ``settings.exact_below``, FAISS above."""

    def __init__(self, dim: int, settings: IndexConfig | None = None, encoder: str = ""):
        self.dim, self.settings, self.encoder = dim, settings or IndexConfig(), encoder
        self.entries: dict[str, list] = {f: [] for f in ENTRY_FIELDS}
        self.keys = np.zeros(0, dtype=np.int64)  # one per entry, increasing; FAISS ids are key * m + j
        self.next_key = 0
        self.centroids = np.zeros((0, self.settings.per_trajectory, dim), dtype=np.float32)  # exact mode only
        self.faiss = None
        self.coder, self.codes = None, np.zeros((0, self.settings.per_trajectory, 0), dtype=np.uint8)  # FAISS mode, rescore
        self._row: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def mode(self) -> str:
        return "exact" if self.faiss is None else "faiss"

    @property
    def ids(self) -> list[str]:
        return self.entries["traj_id"]

    def add(self, entries: list[dict], centroids: np.ndarray) -> None:
        """Append trajectories (``entries``: dicts of :data:`ENTRY_FIELDS`, ``centroids``: (n, m, D));
        an id already in the index, or twice in ``entries``, is an :class:`InputError`."""
        centroids = np.asarray(centroids, dtype=np.float32)
        m = self.settings.per_trajectory
        if centroids.shape != (len(entries), m, self.dim):
            raise InputError(f"memory index: centroids of shape {centroids.shape}, expected ({len(entries)}, {m}, {self.dim})")
        ids = [e["traj_id"] for e in entries]
        dup = sorted({i for i in ids if i in self._row} | {i for i, n in Counter(ids).items() if n > 1})
        if dup:
            raise InputError(f"memory index: trajectory ids already indexed or repeated: {dup[:5]}")
        keys = np.arange(self.next_key, self.next_key + len(entries), dtype=np.int64)
        self.next_key += len(entries)
        for e in entries:
            for f in ENTRY_FIELDS:
                self.entries[f].append(str(e[f]))
        self._row.update((i, len(self.keys) + n) for n, i in enumerate(ids))
        self.keys = np.concatenate([self.keys, keys])
        if self.faiss is not None:
            self.faiss.add_with_ids(centroids.reshape(-1, self.dim), _vector_ids(keys, m))
            if self.coder is not None:
                self.codes = np.concatenate([self.codes, self._encode(centroids)])
            return
        self.centroids = np.concatenate([self.centroids, centroids])
        if len(self) >= self.settings.exact_below:
            self._to_faiss()

    def remove(self, traj_ids=(), scene_id: str | None = None) -> int:
        """Drop trajectories by id, or every trajectory of a scene (a deleted home); returns how many."""
        drop = set(traj_ids) | ({t for t, s in zip(self.ids, self.entries["scene_id"]) if s == scene_id} if scene_id else set())
        rows = sorted(self._row[i] for i in drop if i in self._row)
        if not rows:
            return 0
        keep = np.ones(len(self), dtype=bool)
        keep[rows] = False
        if self.faiss is not None:
            self.faiss.remove_ids(_vector_ids(self.keys[~keep], self.settings.per_trajectory))
            if self.coder is not None:
                self.codes = self.codes[keep]
        else:
            self.centroids = self.centroids[keep]
        self.keys = self.keys[keep]
        self.entries = {f: [v for v, k in zip(vals, keep) if k] for f, vals in self.entries.items()}
        self._row = {i: n for n, i in enumerate(self.ids)}
        return len(rows)

    def search(self, query: np.ndarray, k: int, exclude: set[str] = frozenset()) -> list[tuple[str, float]]:
        """The ``k`` best trajectories for one query's (nq, D) views by s~, best first (ties by id),
        never one in ``exclude``."""
        return self.search_batch([query], k, exclude)[0]

    def search_batch(self, queries: list[np.ndarray], k: int, exclude: set[str] = frozenset()) -> list[list[tuple[str, float]]]:
        """:meth:`search` for many queries; under FAISS their views go in one call."""
        queries = [np.asarray(q, dtype=np.float32) for q in queries]
        if self.faiss is None:
            scored = [(np.arange(len(self)), late_interaction_scores(q, self.centroids)) for q in queries]
        else:
            probes = [summarise_query(q, self.settings.query_vectors) for q in queries]
            sims, vids = self.faiss.search(np.concatenate([p for p, _ in probes]), min(self.settings.fanout, self.faiss.ntotal))
            cuts = np.cumsum([len(p) for p, _ in probes])[:-1]
            scored = [self._aggregate(s, v, w) for s, v, (_, w) in zip(np.split(sims, cuts), np.split(vids, cuts), probes)]
            if self.coder is not None:
                scored = [self._rescore(q, rows, s, k) for q, (rows, s) in zip(queries, scored)]
        ids = self.ids
        out = []
        for rows, scores in scored:
            top = _best(scores, k + len(exclude))
            pairs = []
            for r in top:  # best first; a few more than k, for the ties and the excluded
                if ids[rows[r]] not in exclude:
                    pairs.append((ids[rows[r]], float(scores[r])))
                if len(pairs) >= k and scores[r] < pairs[k - 1][1]:
                    break
            pairs.sort(key=lambda p: (-p[1], p[0]))
            out.append(pairs[:k])
        return out

    def _aggregate(self, sims: np.ndarray, vids: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One query's FAISS hits (per query vector: similarities, best first, and vector ids) and
        the vectors' weights -> (rows, s~ per row): each vector's floor (its last similarity),
        raised by its best centroid of each trajectory it reached."""
        m = self.settings.per_trajectory
        found = vids >= 0
        floor = np.where(found, sims, np.inf).min(1)
        vec = np.broadcast_to(np.arange(len(sims))[:, None], sims.shape)[found]
        key, sim = vids[found] // m, sims[found]
        _, first = np.unique(vec * self.next_key + key, return_index=True)  # hits come best first: a pair's first is its best
        keys, col = np.unique(key[first], return_inverse=True)
        v = vec[first]
        gain = weights[v] * (sim[first] - floor[v])
        scores = float(weights @ floor) + np.bincount(col, weights=gain, minlength=len(keys))
        return self._rows(keys), scores

    def _rows(self, keys: np.ndarray) -> np.ndarray:
        """Rows of sorted keys: keys only grow, so the rows are in key order; with no gap (nothing
        removed) a key's row is its offset from the first."""
        if len(self.keys) and self.keys[-1] - self.keys[0] == len(self.keys) - 1:
            return keys - self.keys[0]
        return np.searchsorted(self.keys, keys)

    def _rescore(self, query: np.ndarray, rows: np.ndarray, scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``rescore`` (at least ``k``) best rows by s~, scored by late interaction over their decoded centroids."""
        n = max(self.settings.rescore, k)
        rows = rows[_best(scores, n)[:n]]
        m = self.settings.per_trajectory
        decoded = self.coder.sa_decode(self.codes[rows].reshape(len(rows) * m, -1)).reshape(len(rows), m, self.dim)
        return rows, late_interaction_scores(query, decoded)

    def _encode(self, centroids: np.ndarray) -> np.ndarray:
        n, m, d = centroids.shape
        return self.coder.sa_encode(np.ascontiguousarray(centroids.reshape(n * m, d))).reshape(n, m, -1)

    def _to_faiss(self) -> None:
        import faiss

        vectors = self.centroids.reshape(-1, self.dim)
        nlist = max(1, int(4 * np.sqrt(len(vectors))))
        index = faiss.index_factory(self.dim, self.settings.factory.format(nlist=nlist), faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(0)
        train = vectors[rng.choice(len(vectors), min(len(vectors), 64 * nlist), replace=False)]
        index.train(train)
        _set_nprobe(index, self.settings.nprobe)
        index.add_with_ids(vectors, _vector_ids(self.keys, self.settings.per_trajectory))
        if self.settings.rescore:
            self.coder = faiss.index_factory(self.dim, self.settings.rescore_codes, faiss.METRIC_INNER_PRODUCT)
            self.coder.train(train)
            self.codes = self._encode(self.centroids)
        self.faiss, self.centroids = index, self.centroids[:0]

    def save(self, path: Path) -> None:
        """Write the index to directory ``path``, replacing what was there only once all of it is written."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        rows = dict(self.entries, key=self.keys.tolist())
        if self.faiss is None:
            rows["centroids"] = self.centroids.reshape(len(self), -1).tolist()
        else:
            import faiss

            faiss.write_index(self.faiss, str(tmp / FAISS_FILE))
            rows["centroids"] = [None] * len(self)
            if self.coder is not None:
                faiss.write_index(self.coder, str(tmp / CODER_FILE))
                np.save(tmp / CODES_FILE, self.codes)
        table = pa.Table.from_pydict(rows, schema=schemas.spec("memory_index").with_metadata())
        schemas.write_table("memory_index", table, tmp / ENTRIES_FILE)
        meta = {"dim": self.dim, "settings": self.settings.model_dump(), "encoder": self.encoder, "mode": self.mode}
        (tmp / META_FILE).write_text(json.dumps({**meta, "trajectories": len(self), "next_key": self.next_key}, indent=2))
        old = path.with_name(f".{path.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        if path.exists():
            path.rename(old)
        tmp.rename(path)
        shutil.rmtree(old, ignore_errors=True)

    @classmethod
    def load(cls, path: Path) -> MemoryIndex:
        path = Path(path)
        if not (path / META_FILE).exists():
            raise InputError(f"{path / META_FILE}: no memory index here (run `mart index-memory`)")
        meta = json.loads((path / META_FILE).read_text())
        # an index saved before the second pass existed has none
        index = cls(meta["dim"], IndexConfig(**{"rescore": 0, **meta["settings"]}), meta["encoder"])
        table = schemas.read_table("memory_index", path / ENTRIES_FILE)
        if table.num_rows != meta["trajectories"]:
            raise InputError(f"{path / ENTRIES_FILE}: {table.num_rows} entries, index.json says {meta['trajectories']}")
        cols = table.to_pydict()
        index.entries = {f: cols[f] for f in ENTRY_FIELDS}
        index.keys, index.next_key = np.array(cols["key"], dtype=np.int64), meta["next_key"]
        index._row = {i: n for n, i in enumerate(index.ids)}
        if meta["mode"] == "faiss":
            import faiss

            index.faiss = faiss.read_index(str(path / FAISS_FILE))
            _set_nprobe(index.faiss, index.settings.nprobe)
            if index.settings.rescore:
                index.coder = faiss.read_index(str(path / CODER_FILE))
                index.codes = np.load(path / CODES_FILE)
        else:
            m = index.settings.per_trajectory
            index.centroids = np.array(cols["centroids"], dtype=np.float32).reshape(len(index.keys), m, index.dim)
        return index


def load_for(path: Path, memory_ids) -> MemoryIndex:
    """The index at ``path``, checked to hold exactly the trajectories of the memory it serves."""
    index = MemoryIndex.load(path)
    missing, extra = set(memory_ids) - set(index.ids), set(index.ids) - set(memory_ids)
    if missing or extra:
        raise InputError(
            f"{path}: the memory index is stale ({len(missing)} trajectories of the memory not in it, "
            f"{len(extra)} in it not in the memory, e.g. {sorted(missing or extra)[:3]}): rerun `mart index-memory`"
        )
    return index


def _best(scores: np.ndarray, n: int) -> np.ndarray:
    """Positions of the ``n`` best scores and of any tied with the n-th, best first (ties in
    position order): a stable sort of the whole array, cut there, without sorting the rest."""
    if n < len(scores):
        cut = np.partition(scores, len(scores) - n)[len(scores) - n]
        (pos,) = np.nonzero(scores >= cut)
        return pos[np.argsort(-scores[pos], kind="stable")]
    return np.argsort(-scores, kind="stable")


def _vector_ids(keys: np.ndarray, m: int) -> np.ndarray:
    return (np.asarray(keys, dtype=np.int64)[:, None] * m + np.arange(m)).ravel()


def _set_nprobe(index, nprobe: int) -> None:
    import faiss

    try:
        faiss.extract_index_ivf(index).nprobe = nprobe
    except RuntimeError:  # not an IVF index (e.g. HNSW): nothing to probe
        pass
