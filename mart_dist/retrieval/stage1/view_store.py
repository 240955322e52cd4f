"""Stage 1's exact ranking over a memory too large to hold: every trajectory's view descriptors
on disk, chunk by chunk, scored against each query with :func:`~.encoder.set_scores` (the
late interaction the Scene encoder retriever uses), the top k kept.

Layout of a store's folder::

    store.json            the encoder's hash and image set, the dtype, the chunks
    chunk-<i>.npy         the chunk's views back to back, (n_views, D), float16 or float32
    chunk-<i>.json        its trajectories: ids, homes, where each one's views start

A chunk is written atomically once embedded, so an interrupted build resumes at the next chunk.
float16 halves the disk and the reads; the scores are computed in float32 from it (measured against
float32 storage by ``bench/stage1_scale.py``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ...errors import InputError
from ...records import Trajectory
from .encoder import SceneEmbedder, mean_of_maxima, set_maxima, trajectory_views

STORE_FILE = "store.json"


@dataclass(frozen=True)
class Chunk:
    ids: list[str]
    scenes: list[str]
    sets: list[torch.Tensor]  # float32 views per trajectory


def build_store(
    embedder: SceneEmbedder, batches: Iterable[list[Trajectory]], folder: Path, encoder: str, dtype: str = "float16"
) -> Path:
    """Embed each batch of trajectories (a chunk) and write it; a chunk already there is kept."""
    if dtype not in ("float16", "float32"):
        raise InputError(f"view store: dtype must be float16 or float32, got {dtype!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / STORE_FILE).exists():
        held = json.loads((folder / STORE_FILE).read_text())
        if (held["encoder"], held["dtype"]) != (encoder, dtype):
            raise InputError(
                f"{folder / STORE_FILE}: encoder {held['encoder']} ({held['dtype']}) holds this view store, "
                f"not {encoder} ({dtype}); give another folder"
            )
    meta = {"encoder": encoder, "images": embedder.images, "dtype": dtype, "chunks": 0, "trajectories": 0}
    for i, batch in enumerate(batches):
        if not (folder / f"chunk-{i:05d}.json").exists():
            views = [trajectory_views(t, embedder.images, embedder.model.shape.view_px) for t in batch]
            sets = embedder.embed_sets(views)
            _write_chunk(folder, i, batch, sets, dtype)
        meta["chunks"], meta["trajectories"] = i + 1, meta["trajectories"] + len(batch)
    _atomic_json(folder / STORE_FILE, meta)
    return folder


def _write_chunk(folder: Path, i: int, batch: list[Trajectory], sets: list[torch.Tensor], dtype: str) -> None:
    views = torch.cat(sets).numpy().astype(dtype)
    tmp = folder / f".chunk-{i:05d}.npy.tmp"
    with open(tmp, "wb") as f:
        np.save(f, views)
    os.replace(tmp, folder / f"chunk-{i:05d}.npy")
    starts = np.cumsum([0] + [len(s) for s in sets[:-1]]).tolist()
    record = {"ids": [t.traj_id for t in batch], "scenes": [t.scene_id for t in batch], "starts": starts, "n": len(views)}
    _atomic_json(folder / f"chunk-{i:05d}.json", record)  # last: the chunk counts once this is there


def _atomic_json(path: Path, value: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(value))
    os.replace(tmp, path)


def _records(folder: Path) -> Iterator[dict]:
    folder = Path(folder)
    meta_path = folder / STORE_FILE
    if not meta_path.exists():
        raise InputError(f"{meta_path}: no view store here (build it with bench/stage1_scale.py)")
    for i in range(json.loads(meta_path.read_text())["chunks"]):
        yield json.loads((folder / f"chunk-{i:05d}.json").read_text())


def chunks(folder: Path) -> Iterator[Chunk]:
    """The store's chunks, one in memory at a time, as float32."""
    for i, record in enumerate(_records(folder)):
        views = torch.from_numpy(np.load(Path(folder) / f"chunk-{i:05d}.npy").astype(np.float32))
        bounds = [*record["starts"], record["n"]]
        sets = [views[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        yield Chunk(record["ids"], record["scenes"], sets)


@dataclass
class Scores:
    """A store scored for a batch of queries: per trajectory (late interaction with its views)
    and per home (with the union of the views of the home's trajectories, the query's own left out)."""

    ids: list[str]
    scenes: list[str]
    trajectories: np.ndarray  # (queries, trajectories)
    homes: list[str]
    home_of: np.ndarray  # (trajectories,): its home's column in home_scores
    home_scores: np.ndarray  # (queries, homes)
    maxima: list[np.ndarray] | None = None  # keep_maxima: per query, (trajectories, query views) best matches


def all_scores(folder: Path, queries: list[torch.Tensor], own: list[str] | None = None, keep_maxima: bool = False) -> Scores:
    """Every trajectory and every home of the store scored for each query, in one pass over the
    chunks; ``own[q]``: the trajectory query q comes from (not part of its home's union).

    What is kept is allocated before the pass: small arrays kept between each chunk's large
    temporaries fragment the heap (a 20,000-trajectory store went past 24 GB that way)."""
    own = own or [""] * len(queries)
    records = list(_records(folder))
    ids = [i for r in records for i in r["ids"]]
    scenes = [s for r in records for s in r["scenes"]]
    home_index: dict[str, int] = {}
    home_of = np.array([home_index.setdefault(s, len(home_index)) for s in scenes], dtype=np.int64)
    scores = np.zeros((len(queries), len(ids)))
    best = [np.full((len(home_index), v.shape[0]), -np.inf, dtype=np.float32) for v in queries]  # per home, per query view
    kept = [np.zeros((len(ids), v.shape[0]), dtype=np.float32) for v in queries] if keep_maxima else None
    start = 0
    for chunk in chunks(folder):
        stop = start + len(chunk.ids)
        for q, views in enumerate(queries):
            maxima = set_maxima(views, chunk.sets)
            scores[q, start:stop] = mean_of_maxima(maxima)  # set_scores' numbers
            maxima = maxima.numpy()
            if kept is not None:
                kept[q][start:stop] = maxima
            maxima[[j for j, i in enumerate(chunk.ids) if i == own[q]]] = -np.inf  # not in its home's union
            np.maximum.at(best[q], home_of[start:stop], maxima)
        start = stop
    home_scores = np.full((len(queries), len(home_index)), -np.inf)
    for q, rows in enumerate(best):  # a home holding nothing but the query's own stays -inf
        home_scores[q] = np.where(np.isinf(rows).any(1), -np.inf, rows.astype(np.float64).mean(1))
    return Scores(ids, scenes, scores, list(home_index), home_of, home_scores, kept if ids else None)


def home_first(scores: Scores, q: int, k: int, exclude: set[str], n: int | None = None) -> list[str]:
    """Query q's ``k`` best trajectories, homes first: the homes ranked by their union's score,
    each home's trajectories by their own (among the store's first ``n`` trajectories)."""
    n = len(scores.ids) if n is None else n
    homes = scores.home_of[:n]
    present = np.unique(homes)
    out: list[str] = []
    for h in present[np.argsort(-scores.home_scores[q, present], kind="stable")]:
        members = [j for j in np.flatnonzero(homes == h) if scores.ids[j] not in exclude]
        out += [scores.ids[j] for j in sorted(members, key=lambda j: -scores.trajectories[q, j])]
        if len(out) >= k:
            break
    return out[:k]


def top_k(ids: list[str], scores: np.ndarray, k: int, exclude: set[str] = frozenset(), among=None) -> list[str]:
    """One query's ``k`` best ids by ``scores`` (ties: the earlier in the store), without
    ``exclude``; ``among``: only these ids (an index's shortlist)."""
    allowed = np.array([i not in exclude and (among is None or i in among) for i in ids])
    order = np.argsort(-np.where(allowed, scores, -np.inf), kind="stable")[:k]
    return [ids[j] for j in order if allowed[j]]
