"""Stage 1's exact ranking over a memory too large to hold: every trajectory's view descriptors
on disk, chunk by chunk, scored against each query with :func:`~.scene_encoder.set_scores` (the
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

from ..errors import InputError
from ..records import Trajectory
from .scene_encoder import SceneEmbedder, set_scores, trajectory_views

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


def chunks(folder: Path) -> Iterator[Chunk]:
    """The store's chunks, one in memory at a time, as float32."""
    folder = Path(folder)
    meta_path = folder / STORE_FILE
    if not meta_path.exists():
        raise InputError(f"{meta_path}: no view store here (build it with bench/stage1_scale.py store)")
    meta = json.loads(meta_path.read_text())
    for i in range(meta["chunks"]):
        record = json.loads((folder / f"chunk-{i:05d}.json").read_text())
        views = torch.from_numpy(np.load(folder / f"chunk-{i:05d}.npy").astype(np.float32))
        bounds = [*record["starts"], record["n"]]
        sets = [views[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        yield Chunk(record["ids"], record["scenes"], sets)


def all_scores(folder: Path, queries: list[torch.Tensor]) -> tuple[list[str], list[str], np.ndarray]:
    """Every trajectory of the store scored for each query: (ids, homes, scores (queries, trajectories))."""
    ids, scenes, columns = [], [], []
    for chunk in chunks(folder):
        ids += chunk.ids
        scenes += chunk.scenes
        columns.append(np.stack([set_scores(views, chunk.sets) for views in queries]))
    return ids, scenes, np.concatenate(columns, axis=1) if columns else np.zeros((len(queries), 0))


def top_k(ids: list[str], scores: np.ndarray, k: int, exclude: set[str] = frozenset(), among=None) -> list[str]:
    """One query's ``k`` best ids by ``scores`` (ties: the earlier in the store), without
    ``exclude``; ``among``: only these ids (an index's shortlist)."""
    allowed = np.array([i not in exclude and (among is None or i in among) for i in ids])
    order = np.argsort(-np.where(allowed, scores, -np.inf), kind="stable")[:k]
    return [ids[j] for j in order if allowed[j]]
