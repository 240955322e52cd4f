"""Stage 1 on aggregated selective match kernels (ASMK: Tolias, Avrithis and Jégou, ICCV 2013).

Late interaction (:mod:`.encoder`) scores a trajectory by the mean over the query's views of
each view's best match in it, so the expected best match of a random set grows with the set:
among thousands of distractors a long trajectory wins. ASMK compares sets of local descriptors
by visual word instead:

* a **codebook** of ``C`` visual words: spherical k-means of descriptors (no labels);
* an item ``X`` (a trajectory, or one image of it) keeps, per word ``c`` it has, the
  **aggregated residual** ``V(X_c) = sum_{x in X_c} (x - q_c)``, L2-normalised: a burst of similar
  descriptors, or a long set, counts once per word;
* the kernel of two items::

      K(X, Y) = g(X) g(Y) sum_{c in X and Y} w_c s(V(X_c) . V(Y_c)),   s(u) = sign(u)|u|^alpha if u > tau, else 0

  the **selective** function ``s`` silences weak matches (alpha = 3, tau = 0 in the paper);
* ``g(X) = (sum_{c in X} w_c)^(-1/2)`` normalises each item by its own kernel (``s(1) = 1``), so
  that its size does not inflate its score; ``w_c`` is the word's idf, ``log(N / df_c)`` squared
  as the ``asmk`` package weighs it (1 without idf);
* an **inverted file** by word (:class:`InvertedFile`) scores every item of a memory exactly over
  that representation, visiting only the query's words' postings. Binarised residuals (the
  signs, compared by Hamming distance: ``u = 1 - 2 h / D``) cut its memory by 16 against float16.

With ``multiple_assignment`` m > 1 each *query* descriptor goes to its m nearest words (the
memory side keeps one), which recovers matches split by a word boundary. With ``unit: image`` each
image of a trajectory is an item and a trajectory takes its best image's score.

Why not the ``asmk`` package (HOW and FIRe's implementation): its inverted file cannot remove an
item, needs image ids that run consecutively, recomputes every item's norm on each addition,
stores itself as a pickle and builds a Cython extension at install. The math is the paper's;
this module writes it over numpy, with faiss for the k-means and the word assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KernelSettings:
    words: int = 1024  # the codebook's size C
    alpha: float = 3.0  # the selective function's exponent
    tau: float = 0.0  # its threshold: a word's match below it counts nothing
    multiple_assignment: int = 1  # words per query descriptor
    binary: bool = False  # residuals as sign bits (Hamming similarity)
    idf: bool = True  # weigh words by idf (else every word 1)


class Codebook:
    """Visual words: unit centroids of a spherical k-means of descriptors, and their assignment."""

    def __init__(self, centroids: np.ndarray):
        import faiss

        self.centroids = np.ascontiguousarray(centroids, dtype=np.float32)
        self.search = faiss.IndexFlatIP(self.centroids.shape[1])
        self.search.add(self.centroids)

    @classmethod
    def train(cls, sample: np.ndarray, words: int, seed: int = 0, iterations: int = 20) -> Codebook:
        import faiss

        sample = np.ascontiguousarray(sample, dtype=np.float32)
        if len(sample) < words:
            raise ValueError(f"codebook: {len(sample)} descriptors cannot train {words} words")
        kmeans = faiss.Kmeans(sample.shape[1], words, niter=iterations, seed=seed, spherical=True, verbose=False)
        kmeans.train(sample)
        return cls(kmeans.centroids)

    def __len__(self) -> int:
        return len(self.centroids)

    def assign(self, descriptors: np.ndarray, m: int = 1) -> np.ndarray:
        """(n, D) -> (n, m) word ids, nearest first."""
        return self.search.search(np.ascontiguousarray(descriptors, dtype=np.float32), m)[1]


def aggregate(
    descriptors: np.ndarray, codebook: Codebook, m: int = 1, assigned: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One item's (n, D) descriptors -> (its words (u,), their unit aggregated residuals (u, D)).
    With ``m`` > 1 a descriptor counts in each of its m nearest words; ``assigned``: its (n, m)
    words already found (a batch of items assigned in one search)."""
    x = np.asarray(descriptors, dtype=np.float32)
    assigned = codebook.assign(x, m) if assigned is None else assigned
    rows = np.repeat(np.arange(len(x)), assigned.shape[1])
    words, inverse = np.unique(assigned.ravel(), return_inverse=True)
    residuals = np.zeros((len(words), x.shape[1]), dtype=np.float32)
    np.add.at(residuals, inverse, x[rows] - codebook.centroids[assigned.ravel()])
    norms = np.linalg.norm(residuals, axis=1, keepdims=True)
    return words, residuals / np.maximum(norms, 1e-12)


def selective(u: np.ndarray, alpha: float, tau: float) -> np.ndarray:
    """s(u) = sign(u)|u|^alpha where u > tau, else 0."""
    return np.where(u > tau, np.sign(u) * np.abs(u) ** alpha, 0.0)


def pack_signs(residuals: np.ndarray) -> np.ndarray:
    """(u, D) -> (u, D / 8) uint8: each residual's sign bits."""
    return np.packbits(residuals > 0, axis=1)


def hamming_similarity(packed: np.ndarray, query: np.ndarray, dim: int) -> np.ndarray:
    """(E, D/8) packed signs against one packed query residual -> (E,) 1 - 2 h / D."""
    h = np.bitwise_count(np.bitwise_xor(packed, query[None, :])).sum(1, dtype=np.int32)
    return 1.0 - 2.0 * h / dim


class InvertedFile:
    """Items' aggregated residuals by word; every item scored exactly for a query.

    Items are appended (:meth:`add`) and removed (:meth:`remove`) by id; each item belongs to a
    *group* (its trajectory) and a query's score of a group is its best item's. The postings are
    kept sorted by word (rebuilt lazily after a change); idf and each item's norm follow the live
    items, so a removal changes them as an addition does."""

    def __init__(self, codebook: Codebook, settings: KernelSettings = KernelSettings()):
        self.codebook, self.settings = codebook, settings
        self.dim = codebook.centroids.shape[1]
        self.groups: list[str] = []  # group id per group row
        self._group_row: dict[str, int] = {}
        self._item_group: list[int] = []  # group row per item
        self._alive: list[bool] = []
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []  # per item added: words, residuals (or signs)
        self._words = np.zeros(0, dtype=np.int32)  # postings: word, item, residual
        self._items = np.zeros(0, dtype=np.int32)
        self._codes = np.zeros((0, self.dim // 8 if settings.binary else self.dim), np.uint8 if settings.binary else np.float16)
        self._dirty = True

    def __len__(self) -> int:
        return sum(1 for g in self._group_alive() if g)

    def add(self, groups: list[str], items: list[np.ndarray]) -> None:
        """Items (each an (n, D) set of descriptors: a trajectory's, or one image's) of ``groups``
        (their trajectories, one per item; several items may share one), assigned in one search."""
        assigned = self.codebook.assign(np.concatenate(items)) if items else None
        bounds = np.cumsum([0] + [len(x) for x in items])
        self.add_aggregated(
            groups, [aggregate(x, self.codebook, assigned=assigned[a:b]) for x, a, b in zip(items, bounds, bounds[1:])]
        )

    def add_aggregated(self, groups: list[str], aggregated: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Items already aggregated (:func:`aggregate`'s words and unit residuals, one per item) of ``groups``."""
        alive = self._group_alive()  # once: it walks every item
        removed = {g for g in groups if g in self._group_row and not alive[self._group_row[g]]}
        if removed:
            raise ValueError(f"inverted file: {sorted(removed)[:5]} were removed; add them under new ids")
        for group, (words, residuals) in zip(groups, aggregated):
            row = self._group_row.setdefault(group, len(self.groups))
            if row == len(self.groups):
                self.groups.append(group)
            codes = pack_signs(residuals) if self.settings.binary else residuals.astype(np.float16)
            self._item_group.append(row)
            self._alive.append(True)
            self._pending.append((words.astype(np.int32), codes))
        self._dirty = True

    def remove(self, groups: set[str]) -> None:
        """Drop every item of these groups; an unknown id is an error."""
        unknown = sorted(g for g in groups if g not in self._group_row)
        if unknown:
            raise ValueError(f"inverted file: no such trajectories: {unknown[:5]}")
        rows = {self._group_row[g] for g in groups}
        for i, g in enumerate(self._item_group):
            if g in rows:
                self._alive[i] = False
        self._dirty = True

    def _group_alive(self) -> list[bool]:
        alive = [False] * len(self.groups)
        for g, a in zip(self._item_group, self._alive):
            alive[g] = alive[g] or a
        return alive

    def _compact(self) -> None:
        """Fold pending items into the postings, drop removed ones, sort by word; idf and norms."""
        if not self._dirty:
            return
        first = len(self._alive) - len(self._pending)
        if self._pending:
            words = np.concatenate([self._words, *(w for w, _ in self._pending)])
            items = np.concatenate(
                [self._items, *(np.full(len(w), first + i, dtype=np.int32) for i, (w, _) in enumerate(self._pending))]
            )
            codes = np.concatenate([self._codes, *(c for _, c in self._pending)])
            self._pending = []
        else:
            words, items, codes = self._words, self._items, self._codes
        keep = np.asarray(self._alive, dtype=bool)[items] if len(items) else np.zeros(0, dtype=bool)
        order = np.argsort(words[keep], kind="stable")
        self._words, self._items, self._codes = words[keep][order], items[keep][order], codes[keep][order]
        C = len(self.codebook)
        self._offsets = np.concatenate([[0], np.cumsum(np.bincount(self._words, minlength=C))])
        n_items = int(np.sum(self._alive))
        df = np.diff(self._offsets)  # an item holds a word once
        self.weights = (
            np.where(df > 0, np.log(max(n_items, 1) / np.maximum(df, 1)) ** 2, 0.0) if self.settings.idf else np.ones(C)
        )
        norm = np.bincount(self._items, weights=self.weights[self._words], minlength=len(self._alive))
        self._gamma = np.where(norm > 0, 1.0 / np.sqrt(np.maximum(norm, 1e-12)), 0.0)
        self._item_group_arr = np.asarray(self._item_group, dtype=np.int64)
        self._dirty = False

    def scores(self, descriptors: np.ndarray) -> np.ndarray:
        """A query's (n, D) descriptors -> every group's score (its best item's kernel), by group row;
        removed groups and groups sharing no word with the query get -inf and 0."""
        self._compact()
        s = self.settings
        words, residuals = aggregate(descriptors, self.codebook, s.multiple_assignment)
        hit, contribution = [], []
        for w, r in zip(words, residuals):
            a, b = self._offsets[w], self._offsets[w + 1]
            if a == b or self.weights[w] == 0:
                continue
            if s.binary:
                u = hamming_similarity(self._codes[a:b], pack_signs(r[None])[0], self.dim)
            else:
                u = self._codes[a:b].astype(np.float32) @ r
            hit.append(self._items[a:b])
            contribution.append(self.weights[w] * selective(u, s.alpha, s.tau))
        n = len(self._alive)
        item_scores = np.bincount(np.concatenate(hit), np.concatenate(contribution), n) if hit else np.zeros(n)
        q_norm = float(self.weights[words].sum())
        item_scores *= self._gamma / np.sqrt(max(q_norm, 1e-12))
        out = np.full(len(self.groups), -np.inf)
        alive = np.asarray(self._alive, dtype=bool)
        np.maximum.at(out, self._item_group_arr[alive], item_scores[alive])
        return out

    def search(self, descriptors: np.ndarray, k: int, exclude: set[str] = frozenset()) -> list[tuple[str, float]]:
        """The ``k`` best groups (id, score) for the query, ties by the earlier added."""
        scores = self.scores(descriptors)
        for g in exclude:
            if g in self._group_row:
                scores[self._group_row[g]] = -np.inf
        order = np.argsort(-scores, kind="stable")[:k]
        return [(self.groups[j], float(scores[j])) for j in order if np.isfinite(scores[j])]

    def bytes_per_group(self) -> float:
        """The postings' bytes (word, item, code) per live group."""
        self._compact()
        total = self._words.nbytes + self._items.nbytes + self._codes.nbytes
        return total / max(len(self), 1)
