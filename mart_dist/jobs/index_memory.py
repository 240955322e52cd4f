"""Job ``index-memory``: stage 1's memory index, embedded with Ray Data.

The memory's Parquet is read with ``ray.data.read_parquet`` and embedded by ``map_batches`` in
tasks (:func:`embed_centroids`, the scene encoder loaded once per worker process): each batch of
trajectories becomes their views' embeddings and then ``index.per_trajectory`` centroids. The
driver gathers the centroids and writes :class:`~mart_dist.retrieval.stage1.index.MemoryIndex` to
``<memory_dir>/index/<split>/``. On a cluster the tasks spread over the nodes, and those on a
lost node run again on the others. Fewer new trajectories than ``in_process_below`` are embedded
by the same function in the driver's process: no Ray Data start-up for a small memory.

A rerun updates the index in place: trajectories new to the memory are embedded and appended,
those no longer in it are removed, and nothing else is embedded again. An index built by another
encoder, another image set or other index settings is rebuilt.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import schemas
from ..config import IndexMemoryConfig
from ..errors import InputError
from ..profiling import phase
from ..ray_runtime import init_ray
from ..retrieval.stage1.index import ENTRY_FIELDS, META_FILE, MemoryIndex

INDEX_DIR = "index"


def index_path(memory_dir: Path, split: str) -> Path:
    return Path(memory_dir) / INDEX_DIR / split


@functools.lru_cache(maxsize=2)
def _stage1(encoder: str, images: str | None, identity: str):
    """The encoder, loaded once per worker process (``identity`` keys it: a retrained file at
    the same path is loaded anew)."""
    from ..retrieval.stage1.encoder import load_stage1

    return load_stage1(Path(encoder), images)


def embed_centroids(batch, encoder: str, images: str | None, identity: str, per_trajectory: int, threads: int):
    """A Ray Data task: a batch of memory rows (pyarrow) -> their entries and flattened centroids.

    A task, not an actor: a task on a lost node is rerun wherever a CPU is free, while a
    restarted actor waits for its own CPU, which a small cluster may never have again."""
    import torch

    from ..records import Trajectory, from_row
    from ..retrieval.stage1.encoder import trajectory_views
    from ..retrieval.stage1.index import summarise

    torch.set_num_threads(threads)
    e = _stage1(encoder, images, identity)
    trajs = [from_row(Trajectory, r) for r in batch.to_pylist()]
    sets = [
        s.numpy().astype(np.float32) for s in e.embed_sets([trajectory_views(t, e.images, e.model.shape.view_px) for t in trajs])
    ]
    out = {f: np.array([getattr(t, f) for t in trajs]) for f in ENTRY_FIELDS}
    out["centroids"] = np.stack([summarise(s, per_trajectory).ravel() for s in sets])
    return out


def encoder_identity(cfg: IndexMemoryConfig) -> tuple[str, int]:
    """What the index's vectors depend on (the encoder's config hash and the images it sees), and their size."""
    from ..retrieval.stage1.encoder import encoder_meta

    shape, meta = encoder_meta(cfg.scene_encoder)
    return f"{meta['config_hash']}:{cfg.images or meta['config']['images']}", shape.dim


def embed(cfg: IndexMemoryConfig, memory_files: list[Path], traj_ids: set[str]) -> dict[str, np.ndarray]:
    """The centroids of ``traj_ids`` (rows of ``memory_files``), columns sorted by traj_id: in one
    Ray Data pass, or under ``in_process_below`` trajectories in this process."""
    embedding = _embed_here if len(traj_ids) < cfg.in_process_below else _embed_with_ray_data
    parts = embedding(cfg, memory_files, traj_ids)
    cols = {k: np.concatenate([p[k] for p in parts]) for k in (*ENTRY_FIELDS, "centroids")} if parts else {}
    if not parts or len(set(cols["traj_id"])) != len(traj_ids):
        raise InputError(f"{memory_files}: embedded {len(cols.get('traj_id', []))} of {len(traj_ids)} trajectories")
    order = np.argsort(cols["traj_id"])
    return {k: v[order] for k, v in cols.items()}


def _embed_kwargs(cfg: IndexMemoryConfig) -> dict:
    return {
        "encoder": str(cfg.scene_encoder),
        "images": cfg.images,
        "identity": encoder_identity(cfg)[0],
        "per_trajectory": cfg.index.per_trajectory,
        "threads": max(1, int(cfg.worker_num_cpus)),
    }


def _embed_here(cfg: IndexMemoryConfig, memory_files: list[Path], traj_ids: set[str]) -> list[dict]:
    """:func:`embed_centroids` on ``batch_size`` rows at a time, in this process (its torch
    threads as a Ray Data task's, then restored)."""
    import pyarrow.compute as pc
    import torch

    wanted = sorted(traj_ids)
    tables = [schemas.read_table("memory", f) for f in memory_files]
    rows = [t.filter(pc.is_in(t.column("traj_id"), value_set=pa.array(wanted))) for t in tables]
    kwargs, threads = _embed_kwargs(cfg), torch.get_num_threads()
    try:
        return [embed_centroids(t.slice(a, cfg.batch_size), **kwargs) for t in rows for a in range(0, len(t), cfg.batch_size)]
    finally:
        torch.set_num_threads(threads)


def _embed_with_ray_data(cfg: IndexMemoryConfig, memory_files: list[Path], traj_ids: set[str]) -> list[dict]:
    import ray
    from ray.data.expressions import col

    init_ray(cfg.ray)
    ds = ray.data.read_parquet([str(f) for f in memory_files]).filter(expr=col("traj_id").is_in(sorted(traj_ids)))
    # one block per batch: the tasks share the file (a single block would go to one of them)
    ds = ds.repartition(max(cfg.workers, -(-len(traj_ids) // cfg.batch_size)))
    ds = ds.map_batches(
        embed_centroids,
        fn_kwargs=_embed_kwargs(cfg),
        batch_size=cfg.batch_size,
        batch_format="pyarrow",
        concurrency=cfg.workers,
        num_cpus=cfg.worker_num_cpus,
    )
    return list(ds.iter_batches(batch_size=None, batch_format="numpy"))


def index_memory(cfg: IndexMemoryConfig) -> list[dict]:
    """Build or update each split's index (the new trajectories of every split embedded in one
    pass); returns, per split, what changed."""
    t0 = time.perf_counter()
    identity, dim = encoder_identity(cfg)
    todo = {}
    for split in cfg.splits:
        memory_file = Path(cfg.memory_dir) / "memory" / f"{split}.parquet"
        ids = schemas.read_columns("memory", memory_file, ["traj_id"]).column("traj_id").to_pylist()
        path = index_path(cfg.memory_dir, split)
        index = MemoryIndex.load(path) if (path / META_FILE).exists() else None
        if index is None or index.encoder != identity or index.settings != cfg.index:
            index = MemoryIndex(dim, cfg.index, identity)
        removed = index.remove(sorted(set(index.ids) - set(ids)))
        todo[split] = (index, memory_file, sorted(set(ids) - set(index.ids)), removed)
    new = {i for _, _, n, _ in todo.values() for i in n}
    with phase("embedding"):
        cols = embed(cfg, sorted({f for _, f, n, _ in todo.values() if n}), new) if new else {}
    out = []
    for split, (index, _, ids, removed) in todo.items():
        if ids:
            rows = np.flatnonzero(np.isin(cols["traj_id"], ids))
            entries = [{f: cols[f][n] for f in ENTRY_FIELDS} for n in rows]
            index.add(entries, cols["centroids"][rows].reshape(len(rows), cfg.index.per_trajectory, dim))
        path = index_path(cfg.memory_dir, split)
        if ids or removed or not path.exists():
            index.save(path)
        out.append({"split": split, "trajectories": len(index), "added": len(ids), "removed": removed, "mode": index.mode})
        out[-1]["path"] = str(path)
    return [dict(r, seconds=round(time.perf_counter() - t0, 1)) for r in out]
