"""Stage 1 as the memory grows, exact against the index: which error is the encoder's, which the index's.

    python bench/stage1_scale.py RUN DISTRACTORS OUT [--sizes 0,2000,20000] [--dtype float16]

``RUN`` holds a benchmark memory (``memory/test.parquet``, ``tasks/``, ``manifest.json``: a
pipeline's output_dir, or build-memory's) and its stage-1 encoder (``RUN/scene_encoder``, or
``--encoder``). ``DISTRACTORS`` is a build-memory output whose train split holds homes that are
not test homes: the default benchmark with ``train_scenes: 5050`` (train scenes 50 and up are
taken first). For each size the queries are the test trajectories' start panoramas, every other
trajectory a candidate (novel_task); a query whose home has no other test trajectory is skipped.

* exact: every candidate scored by the late interaction, streamed from a view store on disk
  (``OUT/store_<dtype>/``: the test memory, then the distractors, embedded once, ``CHUNK``
  trajectories a chunk; a smaller size reads the store's first chunks);
* index: ``mart index-memory`` of the same memory (``OUT/d<size>/``), its shortlist of 256 per
  query, re-scored exactly: what the Scene encoder retriever does in ``evaluate``;
* homes (a lever): the homes ranked by the late interaction with the union of their
  trajectories' views (the query's own left out), then each home's trajectories by their own;
* contrast (a lever): each query view's best-match scores standardised over the candidates
  before the mean (a view that matches everywhere stops dominating).

Prints top-1 same home and recall@8 for both at each size, and writes ``OUT/stage1_scale.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CHUNK = 256  # trajectories per chunk of the view store
SHORTLIST = 256  # the index's candidates per query (evaluate's default)


def _test_memory(run: Path) -> list:
    from mart_dist import schemas
    from mart_dist.records import Trajectory

    return schemas.read_records("memory", run / "memory" / "test.parquet", Trajectory)


def _distractor_rows(distractors: Path, n: int) -> np.ndarray:
    """Row numbers of the first ``n`` distractor trajectories: train scenes 50 and up, then 0..49."""
    import pyarrow.parquet as pq

    table = pq.read_table(distractors / "memory" / "train.parquet", columns=["traj_id", "scene_id"])
    scene = np.array(table.column("scene_id").to_pylist())
    late = np.array([int(s.split("scene")[1]) < 50 for s in scene])
    rows = np.lexsort((np.array(table.column("traj_id").to_pylist()), scene, late))[:n]
    if len(rows) < n:
        raise SystemExit(f"error: {distractors}: {len(rows)} distractor trajectories, {n} asked for")
    return rows


def _distractor_tables(distractors: Path, rows: np.ndarray):
    """The rows' memory table, ``CHUNK`` rows at a time, reading only the row groups that hold them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parquet = pq.ParquetFile(distractors / "memory" / "train.parquet")
    bounds = np.cumsum([0] + [parquet.metadata.row_group(g).num_rows for g in range(parquet.num_row_groups)])
    for start in range(0, len(rows), CHUNK):
        take = rows[start : start + CHUNK]
        groups = np.searchsorted(bounds, take, side="right") - 1
        parts = []
        for g in np.unique(groups):
            local = take[groups == g] - bounds[g]
            parts.append(parquet.read_row_group(int(g)).take(local))
        yield pa.concat_tables(parts)


def _batches(run: Path, distractors: Path, rows: np.ndarray):
    from mart_dist.records import Trajectory, from_row

    test = _test_memory(run)
    yield from (test[i : i + CHUNK] for i in range(0, len(test), CHUNK))
    for table in _distractor_tables(distractors, rows):
        yield [from_row(Trajectory, r) for r in table.to_pylist()]


def measure(
    run: Path, distractors: Path, sizes: list[int], encoder: Path, out: Path, dtype: str, shortlist: int = SHORTLIST
) -> dict:
    from mart_dist.images import decode_png
    from mart_dist.retrieval.scene_encoder import encoder_meta, load_stage1
    from mart_dist.retrieval.view_store import all_scores, build_store, home_first, top_k

    embedder = load_stage1(encoder)
    test = _test_memory(run)
    rows = _distractor_rows(distractors, max(sizes)) if max(sizes) else np.zeros(0, dtype=int)
    t0 = time.perf_counter()
    store = build_store(
        embedder, _batches(run, distractors, rows), out / f"store_{dtype}", encoder_meta(encoder)[1]["config_hash"], dtype
    )
    report = {"store_s": round(time.perf_counter() - t0, 1), "dtype": dtype, "sizes": {}}
    homes = {s: sum(t.scene_id == s for t in test) for s in {t.scene_id for t in test}}
    queries = [t for t in test if homes[t.scene_id] > 1]
    views = [embedder.query(decode_png(t.steps[0].image)) for t in queries]
    t0 = time.perf_counter()
    scored = all_scores(store, views, [t.traj_id for t in queries], keep_maxima=True)
    ids, scores = scored.ids, scored.trajectories
    report["score_s"] = round(time.perf_counter() - t0, 1)
    scene_of = dict(zip(ids, scored.scenes))
    for d in sizes:
        n = len(test) + d
        row = {"trajectories": n, "n_queries": len(queries)}
        index = _index(run, distractors, rows[:d], encoder, out / f"d{d}", queries, views, shortlist) if n > shortlist else None
        contrast = [_contrast(scored.maxima[q][:n]) for q in range(len(queries))]
        ranked = {
            "exact": [top_k(ids[:n], scores[q, :n], 8, {t.traj_id}) for q, t in enumerate(queries)],
            "contrast": [top_k(ids[:n], contrast[q], 8, {t.traj_id}) for q, t in enumerate(queries)],
            "homes": [home_first(scored, q, 8, {t.traj_id}, n) for q, t in enumerate(queries)],
        }
        if index is not None:
            ranked["index"] = [top_k(ids[:n], scores[q, :n], 8, {t.traj_id}, index[q]) for q, t in enumerate(queries)]
        for name, tops in ranked.items():
            row[f"{name}.top1_same_scene"] = float(np.mean([scene_of[top[0]] == t.scene_id for top, t in zip(tops, queries)]))
            row[f"{name}.recall_at_8"] = float(
                np.mean([any(scene_of[i] == t.scene_id for i in top) for top, t in zip(tops, queries)])
            )
        report["sizes"][str(d)] = row
        print(json.dumps({d: row}), flush=True)
    return report


def _contrast(maxima: np.ndarray) -> np.ndarray:
    """A lever against burstiness: each query view's best-match scores standardised over the
    candidates before they are averaged, so that a view every home matches (a grey wall, a door)
    weighs what a distinctive one does."""
    z = (maxima - maxima.mean(0)) / (maxima.std(0) + 1e-6)
    return z.mean(1)


def _index(
    run: Path, distractors: Path, rows: np.ndarray, encoder: Path, root: Path, queries, views, shortlist: int = SHORTLIST
) -> list[set[str]]:
    """``mart index-memory`` of the test memory plus these distractors; each query's shortlist."""
    from mart_dist import schemas
    from mart_dist.retrieval.index import MemoryIndex

    if not (root / "index" / "test").exists():
        test_table = schemas.read_table("memory", run / "memory" / "test.parquet")
        tables = [test_table, *(t.select(test_table.column_names) for t in _distractor_tables(distractors, rows))]
        schemas.write_batches("memory", iter(tables), root / "memory" / "test.parquet")
        shutil.copytree(run / "tasks", root / "tasks", dirs_exist_ok=True)
        shutil.copy(run / "manifest.json", root / "manifest.json")
        cmd = [sys.executable, "-m", "mart_dist", "index-memory", "--config", "jobs/index_memory.yaml"]
        subprocess.run([*cmd, f"memory_dir={root}", f"scene_encoder={encoder}", "splits=[test]"], check=True)
    index = MemoryIndex.load(root / "index" / "test")
    return [{i for i, _ in index.search(v.numpy(), shortlist, {t.traj_id})} for v, t in zip(views, queries)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a benchmark memory with memory/test.parquet (and scene_encoder/)")
    p.add_argument("distractors", type=Path, help="a build-memory output whose train split holds other homes")
    p.add_argument("out", type=Path, help="where the view store, the indexes and the JSON go")
    p.add_argument("--sizes", default="0,2000,20000", help="distractor trajectories (default 0,2000,20000)")
    p.add_argument("--dtype", default="float16", choices=["float16", "float32"], help="the view store's (default float16)")
    p.add_argument("--encoder", type=Path, default=None, help="stage 1's encoder (default RUN/scene_encoder)")
    p.add_argument("--shortlist", type=int, default=SHORTLIST, help=f"the index's candidates per query (default {SHORTLIST})")
    a = p.parse_args()
    encoder = a.encoder or a.run / "scene_encoder"
    needs = (
        (a.run / "memory" / "test.parquet", "mart build-memory (or mart pipeline) with output_dir RUN"),
        (encoder / "scene_encoder.json", "mart pretrain-scene-encoder with export_dir RUN/scene_encoder"),
        (a.distractors / "memory" / "train.parquet", "mart build-memory --config jobs/build_memory.yaml, 5,050 train scenes"),
    )
    for path, command in needs:
        if not path.exists():
            print(f"error: {path}: missing (build it with {command})", file=sys.stderr)
            return 2
    a.out.mkdir(parents=True, exist_ok=True)
    report = measure(a.run, a.distractors, [int(s) for s in a.sizes.split(",")], encoder, a.out, a.dtype, a.shortlist)
    (a.out / f"stage1_scale_{a.dtype}_shortlist{a.shortlist}.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
