"""How stage 1's memory index holds as the memory grows. Run by hand, in this order:

    python bench/memory_scale.py quality --run RUN --distractors DIR
    python bench/memory_scale.py stage1  --run RUN --distractors runs/scene_encoders/distractors/<hash>
    python bench/memory_scale.py pooling --run RUN
    python bench/memory_scale.py embed   --run RUN --distractors DIR --n 4000
    python bench/memory_scale.py cost    --run RUN --distractors DIR
    python bench/memory_scale.py report  # the tables, and runs/memory_scale/memory_scale.png

``--run`` is a finished default pipeline (its memory, scene encoder and scorer). ``--distractors``
is a build-memory output whose train split holds homes that are not test homes: the default
benchmark with ``train_scenes: 5050`` (its train scenes 50..5049 are the extra homes, its test
split is the default one), or pretrain-scene-encoder's distractor memory
(``<cache_dir>/distractors/<hash>/``, generated homes of their own seeds). Every part writes ``runs/memory_scale/<part>.json``.

* quality: the test memory plus 0, 2,000 and 20,000 of those homes' expert trajectories; for
  each, ``mart index-memory`` and ``mart evaluate`` (PA, RAP, Scene encoder, MART or ``--methods``,
  the default run's settings with a two-reference probe: the probe's PA episodes give o_1;
  ``python bench/compare_runs.py runs/memory_scale/d0 runs/memory_scale/d20000`` pairs them). Also
  stage 1 through a FAISS index of the same memory against its exact scan (in this process).
* stage1: stage 1 alone (no rollouts) through the memory index as evaluate uses it, at each
  distractor size: ``mart index-memory`` of the test memory plus the distractors, then the Scene
  encoder retriever (index shortlist of 256, re-scored) on each test trajectory's start panorama
  against every other trajectory (novel_task): top-1 same home and recall@8. ``--run`` needs only
  a memory (``memory/test.parquet``, tasks, manifest); ``--encoder`` (default the run's) and
  ``--tag`` (a suffix of the folders and the JSON) compare encoders on the same distractors.
* pooling: what each summary of a trajectory (a mean-pooled vector, 2/4/8 k-means centroids)
  costs stage 1 once its shortlist is re-scored by the full late interaction.
* embed: the index-memory job's Ray Data embedding of ``--n`` trajectories with 1 and 2 actors.
* cost: 10^3..10^6 trajectories drawn from the real embeddings' distribution (below): build
  time, one query and batches of 64 (p50/p99), recall@10 of FAISS against the exact scan of the
  same centroids, bytes per trajectory on disk and in memory. LanceDB is measured beside FAISS
  when it is installed (``pip install lancedb``), as the choice of library was.

Synthetic trajectories: a home's mean (of its trajectories' centroids) is drawn from a Gaussian
fitted to the real homes' means (covariance shrunk 10% towards its diagonal); a trajectory is
that mean plus the residuals (its centroids minus its home's mean) of a real trajectory drawn at
random, renormalised. A query is a home's mean plus a real o_1's residuals (its views minus its
home's mean). Real: the default run's 360 trajectories
and 2,000 distractor trajectories, embedded by its scene encoder.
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

OUT = Path("runs/memory_scale")
METHODS = ["PA", "RAP", "Scene encoder", "MART"]


def _memory(path: Path):
    from mart_dist import schemas
    from mart_dist.records import Trajectory

    return schemas.read_records("memory", path, Trajectory)


def _tasks(run: Path) -> dict:
    """The run's test tasks by id (a query is a task and its o_1)."""
    from mart_dist import schemas
    from mart_dist.records import Task

    return {t.task_id: t for t in schemas.read_records("tasks", run / "tasks" / "test.parquet", Task)}


def _write_memory(trajs, path: Path) -> None:
    from mart_dist import schemas

    schemas.write_records("memory", trajs, path)


def _distractors(distractors: Path, n: int):
    """The first ``n`` trajectories of the extra homes in scene order: train scenes 50 and up, then
    0..49 (every one a home that is not a test home; the default run's train homes come last)."""
    import pyarrow.parquet as pq

    from mart_dist.records import Trajectory, from_row

    if not (distractors / "memory").exists():  # pretrain-scene-encoder's distractor memory (<cache_dir>/distractors/<hash>/)
        from mart_dist import schemas

        table = schemas.read_table("memory", distractors)
        if table.num_rows < n:
            raise SystemExit(f"{distractors}: only {table.num_rows} distractor trajectories, {n} asked for")
        return [from_row(Trajectory, r) for r in table.slice(0, n).to_pylist()]
    table = pq.read_table(distractors / "memory" / "train.parquet")
    scene = np.array(table.column("scene_id").to_pylist())
    late = np.array([int(s.split("scene")[1]) < 50 for s in scene])
    rows = np.lexsort((np.array(table.column("traj_id").to_pylist()), scene, late))[:n]
    if len(rows) < n:
        raise SystemExit(f"{distractors}: only {len(rows)} distractor trajectories, {n} asked for")
    return [from_row(Trajectory, r) for r in table.take(rows).to_pylist()]


def _mart(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "mart_dist", *args], check=True)


# ---------------------------------------------------------------- stage 1
def stage1(run: Path, distractors: Path, sizes: list[int], encoder: Path | None, tag: str = "") -> dict:
    from mart_dist.images import decode_png
    from mart_dist.retrieval.retrievers import Query
    from mart_dist.retrieval.stage1.encoder import SceneEncoderRetriever, load_stage1
    from mart_dist.retrieval.stage1.index import MemoryIndex

    encoder = encoder or run / "scene_encoder"
    test, out = _memory(run / "memory" / "test.parquet"), {}
    task_of = _tasks(run)
    for d in sizes:
        root = OUT / f"stage1_d{d}{tag}"
        memory = test + (_distractors(distractors, d) if d else [])
        _write_memory(memory, root / "memory" / "test.parquet")
        shutil.copytree(run / "tasks", root / "tasks", dirs_exist_ok=True)
        shutil.copy(run / "manifest.json", root / "manifest.json")
        t0 = time.perf_counter()
        _mart(
            "index-memory",
            "--config",
            "jobs/index_memory.yaml",
            f"memory_dir={root}",
            f"scene_encoder={encoder}",
            "splits=[test]",
        )
        index_s, t0 = time.perf_counter() - t0, time.perf_counter()
        retriever = SceneEncoderRetriever(load_stage1(encoder), MemoryIndex.load(root / "index" / "test"), 256)
        scene = {t.traj_id: t.scene_id for t in memory}
        top1, recall = [], []
        for traj in test:
            if sum(t.scene_id == traj.scene_id for t in test) < 2:  # no sibling to find
                continue
            cands = [t for t in memory if t.traj_id != traj.traj_id]
            top = retriever.rank(Query(task_of[traj.task_id], "", decode_png(traj.steps[0].image)), cands)[:8]
            top1.append(scene[top[0][0]] == traj.scene_id)
            recall.append(any(scene[i] == traj.scene_id for i, _ in top))
        out[str(d)] = {
            "trajectories": len(memory),
            "top1_same_scene": float(np.mean(top1)),
            "recall_at_8": float(np.mean(recall)),
            "n_queries": len(top1),
            "index_s": index_s,
            "rank_s": time.perf_counter() - t0,
        }
        print(json.dumps({d: out[str(d)]}))
        _save(f"stage1{tag}", out)
    return out


# ---------------------------------------------------------------- quality
def quality(run: Path, distractors: Path, sizes: list[int], methods: list[str] = METHODS) -> dict:
    out: dict = {}
    test = _memory(run / "memory" / "test.parquet")
    for d in sizes:
        root = OUT / f"d{d}"
        (root / "memory").mkdir(parents=True, exist_ok=True)
        if not (root / "memory" / "test.parquet").exists():
            _write_memory(test + (_distractors(distractors, d) if d else []), root / "memory" / "test.parquet")
        shutil.copytree(run / "tasks", root / "tasks", dirs_exist_ok=True)
        shutil.copy(run / "manifest.json", root / "manifest.json")  # the benchmark the episodes run on
        t0 = time.perf_counter()
        encoder = f"scene_encoder={run / 'scene_encoder'}"
        _mart("index-memory", "--config", "jobs/index_memory.yaml", f"memory_dir={root}", encoder, "splits=[test]")
        index_s = time.perf_counter() - t0
        evaluation = root / "evaluation"
        t0 = time.perf_counter()
        _mart("evaluate", "--config", str(_evaluate_config(run, root, methods)))
        row = {"trajectories": len(test) + d, "index_s": index_s, "evaluate_s": time.perf_counter() - t0}
        results = json.loads((evaluation / "results.json").read_text())
        for p in ("with_own", "novel_task"):
            row[p] = {m: {"sr": results[p][m]["sr"], **results["retrieval"][p].get(m, {})} for m in methods if m in results[p]}
        # "none" (late interaction over the whole memory, padded at once) needs about 1 GB per
        # 1,000 trajectories: only the index variants here
        row["faiss_stage1"] = _stage1_variants(run, root, ("exact", "faiss")) if d else None
        out[str(d)] = row
        print(json.dumps({d: row}, indent=1))
        _save("quality", out)
    return out


def _evaluate_config(run: Path, root: Path, methods: list[str]) -> Path:
    import yaml

    default = json.loads((run / "stages" / "evaluate.json").read_text())["config"]
    cfg = {
        **{k: default[k] for k in ("repeats", "top_k", "rerank_k", "ray", "retrieval", "seed", "episode")},
        # the probe gives o_1 (its PA episodes, the same as the default run's); its references
        # serve only the Oracle, which is not compared here
        "probe": {**default["probe"], "references_per_task": 2, "repeats": 1},
        "memory_dir": str(root),
        "scorer_dir": default["scorer_dir"],
        "scene_encoder": default["scene_encoder"],
        "memory_index": str(root / "index" / "test"),
        "output_dir": str(root / "evaluation"),
        "methods": methods,
        "mlflow": {"enabled": False},
    }
    path = root / "evaluate.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _stage1_variants(run: Path, root: Path, variants=("none", "exact", "faiss")) -> dict:
    """Stage 1 (own o_1 as the query, novel_task): without an index (late interaction over the
    whole memory), through the index as built (exact scan below its threshold), and through a
    FAISS index of the same centroids: top-1 same home, and the top-8 overlap with no index."""
    from mart_dist.images import decode_png
    from mart_dist.retrieval.retrievers import Query
    from mart_dist.retrieval.stage1.encoder import SceneEncoderRetriever, load_stage1
    from mart_dist.retrieval.stage1.index import MemoryIndex

    task_of = _tasks(run)
    built = MemoryIndex.load(root / "index" / "test")
    indexes = {"none": None, "exact": built}
    if "faiss" in variants:
        indexes["faiss"] = MemoryIndex(built.dim, built.settings.model_copy(update={"exact_below": 0}), built.encoder)
        indexes["faiss"].add([{f: built.entries[f][n] for f in built.entries} for n in range(len(built))], built.centroids)
    memory = _memory(root / "memory" / "test.parquet")
    embedder = load_stage1(run / "scene_encoder")
    scene = {t.traj_id: t.scene_id for t in memory}
    got: dict = {v: [] for v in variants}
    for traj in memory[:160]:
        query = Query(task_of[traj.task_id], "", decode_png(traj.steps[0].image))
        cands = [t for t in memory if t.traj_id != traj.traj_id]
        for v in variants:
            got[v].append(SceneEncoderRetriever(embedder, indexes[v], 256).rank(query, cands)[:8])
    top1 = {k: float(np.mean([scene[r[0][0]] == t.scene_id for r, t in zip(v, memory)])) for k, v in got.items()}
    base = got[variants[0]]
    overlap = {
        v: float(np.mean([len({i for i, _ in a} & {i for i, _ in b}) / 8 for a, b in zip(base, got[v])])) for v in variants
    }
    out = {"top1_same_scene": top1, "top8_overlap_with_" + variants[0]: overlap}
    if "faiss" in variants:
        out["faiss_bytes"] = len(_serialize(indexes["faiss"])) / len(built)
    return out


def _serialize(index) -> bytes:
    import faiss

    return faiss.serialize_index(index.faiss).tobytes()


# ---------------------------------------------------------------- pooling
def pooling(run: Path) -> dict:
    """What summarising a trajectory costs stage 1: per summary (one mean-pooled vector, k-means
    centroids), its shortlist of C candidates re-scored by full late interaction, on the test memory
    plus the train memory as other homes (360 trajectories; query: a test trajectory's own start
    panorama, novel_task)."""
    import torch

    from mart_dist.images import decode_png
    from mart_dist.retrieval.stage1.encoder import late_interaction, load_stage1, pad_sets
    from mart_dist.retrieval.stage1.index import late_interaction_scores, summarise

    test = _memory(run / "memory" / "test.parquet")
    memory = test + _memory(run / "memory" / "train.parquet")
    embedder = load_stage1(run / "scene_encoder")
    sets = embedder.memory(memory)
    queries = [embedder.query(decode_png(t.steps[0].image)) for t in test]
    q, qm = pad_sets(queries)
    r, rm = pad_sets(sets)
    full = late_interaction(q, qm, r, rm).numpy()
    n = len(test)
    full[np.arange(n), np.arange(n)] = -9  # novel_task: the own trajectory is not a candidate
    scene = np.array([t.scene_id for t in memory])
    truth8 = np.argsort(-full, 1)[:, :8]
    summaries = {"mean-pooled vector": [torch.nn.functional.normalize(s.mean(0), dim=0).numpy()[None] for s in sets]}
    summaries |= {f"{m} centroids": [summarise(s.numpy(), m) for s in sets] for m in (2, 4, 8)}
    out = {
        "full late interaction": {
            "per_trajectory": float(np.mean([len(s) for s in sets])),
            "top1": float(np.mean(scene[truth8[:, 0]] == scene[:n])),
        }
    }
    for name, summary in summaries.items():
        approx = np.stack([late_interaction_scores(qv.numpy(), np.stack(summary)) for qv in queries])
        approx[np.arange(n), np.arange(n)] = -9
        row = {"per_trajectory": len(summary[0]), "top1_summary_alone": float(np.mean(scene[approx.argmax(1)] == scene[:n]))}
        for c in (32, 64, 256):
            cand = np.argsort(-approx, 1)[:, :c]
            best = [cd[np.argmax(full[i, cd])] for i, cd in enumerate(cand)]
            row[f"top1_rescored_{c}"] = float(np.mean(scene[best] == scene[:n]))
            row[f"recall8_in_{c}"] = float(np.mean([len(set(a) & set(b)) / 8 for a, b in zip(truth8, cand)]))
        out[name] = row
    print(json.dumps(out, indent=1))
    _save("pooling", out)
    return out


# ---------------------------------------------------------------- embed
def embed(distractors: Path, run: Path, n: int) -> dict:
    from mart_dist.config import IndexMemoryConfig, RayConfig
    from mart_dist.jobs.index_memory import embed as ray_data_embed
    from mart_dist.ray_runtime import init_ray

    root = OUT / "embed"
    path = root / "memory" / "test.parquet"
    if not path.exists():
        _write_memory(_distractors(distractors, n), path)
    ids = {t.traj_id for t in _memory(path)}
    init_ray(RayConfig(num_cpus=2))
    out = {"n": n}
    for workers in (1, 2):
        cfg = IndexMemoryConfig(memory_dir=root, scene_encoder=run / "scene_encoder", workers=workers, ray=RayConfig(num_cpus=2))
        t0 = time.perf_counter()
        ray_data_embed(cfg, [path], ids)
        seconds = time.perf_counter() - t0
        out[str(workers)] = {"seconds": seconds, "trajectories_per_s": n / seconds}
        print(workers, "workers:", out[str(workers)])
    out["speedup"] = out["2"]["trajectories_per_s"] / out["1"]["trajectories_per_s"]
    _save("embed", out)
    return out


# ---------------------------------------------------------------- cost
def real_distribution(run: Path, distractors: Path, encoder: Path | None = None):
    """(home means (H, D), residuals of real trajectories' centroids (T, m, D), residuals of real
    o_1 views (Q, 4, D)); a residual is a vector minus the mean of its home's centroids."""
    from mart_dist.images import decode_png
    from mart_dist.retrieval.stage1.encoder import load_stage1
    from mart_dist.retrieval.stage1.index import summarise

    trajs = _memory(run / "memory" / "test.parquet") + _memory(run / "memory" / "train.parquet") + _distractors(distractors, 2000)
    embedder = load_stage1(encoder or run / "scene_encoder")
    cents = np.stack([summarise(s.numpy(), 4) for s in embedder.memory(trajs)])
    scenes = np.array([t.scene_id for t in trajs])
    homes = {s: cents[scenes == s].reshape(-1, cents.shape[-1]).mean(0) for s in np.unique(scenes)}
    residuals = cents - np.stack([homes[s] for s in scenes])[:, None, :]
    queries = np.stack([embedder.query(decode_png(t.steps[0].image)).numpy() for t in trajs[:160]])
    q_res = queries - np.stack([homes[t.scene_id] for t in trajs[:160]])[:, None, :]
    return np.stack(list(homes.values())), residuals.astype(np.float32), q_res.astype(np.float32)


def synthetic(homes, residuals, q_res, n: int, n_queries: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    cov = np.cov(homes, rowvar=False)
    cov = 0.9 * cov + 0.1 * np.diag(np.diag(cov))
    n_homes = max(1, n // 4)
    means = rng.multivariate_normal(homes.mean(0), cov, size=n_homes, method="cholesky").astype(np.float32)
    norm = lambda x: (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)  # noqa: E731
    home = rng.integers(0, n_homes, n)
    trajs = norm(means[home][:, None, :] + residuals[rng.integers(0, len(residuals), n)])
    qh = rng.integers(0, n_homes, n_queries)
    queries = norm(means[qh][:, None, :] + q_res[rng.integers(0, len(q_res), n_queries)])
    return trajs, queries


def cost(
    run: Path,
    distractors: Path,
    sizes: list[int],
    n_queries: int = 200,
    lancedb: bool = True,
    settings: dict | None = None,
    encoder: Path | None = None,
) -> dict:
    """``settings``: IndexConfig fields over the defaults (the rows land in ``cost_<field=value,...>.json``);
    ``encoder``: the embeddings' encoder instead of the run's."""
    import faiss

    from mart_dist.config import IndexConfig
    from mart_dist.retrieval.stage1.index import MemoryIndex, late_interaction_scores

    faiss.omp_set_num_threads(2)
    homes, residuals, q_res = real_distribution(run, distractors, encoder)
    out: dict = {}
    for n in sizes:
        trajs, queries = synthetic(homes, residuals, q_res, n, n_queries)
        entries = [{"traj_id": f"s{k:07d}", "task_id": f"s{k:07d}", "scene_id": "synthetic", "split": "test"} for k in range(n)]
        index = MemoryIndex(trajs.shape[-1], IndexConfig(**{**(settings or {}), "exact_below": 0}))
        t0 = time.perf_counter()
        index.add(entries, trajs)
        build = time.perf_counter() - t0
        one = []
        for q in queries:
            t0 = time.perf_counter()
            index.search(q, 256)
            one.append(time.perf_counter() - t0)
        batches = []
        for b in range(0, n_queries - 63, 64):
            t0 = time.perf_counter()
            index.search_batch(list(queries[b : b + 64]), 256)
            batches.append(time.perf_counter() - t0)
        exact_top, exact_lat = [], []
        for q in queries:  # the exact scan of the same centroids, chunked to bound memory
            t0 = time.perf_counter()
            s = np.concatenate([late_interaction_scores(q, trajs[i : i + 100_000]) for i in range(0, n, 100_000)])
            exact_lat.append(time.perf_counter() - t0)
            exact_top.append(set(np.argsort(-s)[:10]))
        # recall@10: the exact top-10 among the index's 256 candidates, which stage 1 re-scores
        # exactly (stage1_candidates); raw: the index's own top-10 against the exact top-10
        shortlists = index.search_batch(list(queries), 256)
        got = [{int(i[1:]) for i, _ in r} for r in shortlists]
        recall = float(np.mean([len(a & b) / 10 for a, b in zip(got, exact_top)]))
        raw = float(np.mean([len({int(i[1:]) for i, _ in r[:10]} & b) / 10 for r, b in zip(shortlists, exact_top)]))
        path = OUT / "cost_index"
        index.save(path)
        disk = {p.name: p.stat().st_size / n for p in path.iterdir()}
        row = {
            "build_s": build,
            "one_p50_ms": 1e3 * np.percentile(one, 50),
            "one_p99_ms": 1e3 * np.percentile(one, 99),
            "batch64_p50_ms": 1e3 * np.percentile(batches, 50) if batches else None,
            "batch64_p99_ms": 1e3 * np.percentile(batches, 99) if batches else None,
            "exact_one_p50_ms": 1e3 * np.percentile(exact_lat, 50),
            "recall_at_10": recall,
            "raw_recall_at_10": raw,
            "bytes_per_traj_index_memory": (len(_serialize(index)) + index.codes.nbytes) / n,
            "settings": index.settings.model_dump(),
            "bytes_per_traj_disk": disk,
        }
        if n == max(sizes) and lancedb:
            row["lancedb"] = _lancedb(trajs, queries, exact_top)
        out[str(n)] = row
        print(n, json.dumps(row))
        _save(_cost_part(settings), out)
        shutil.rmtree(path, ignore_errors=True)
    return out


def _lancedb(trajs, queries, exact_top) -> dict | None:
    """The same centroids in LanceDB (IVF-PQ, refined), searched per view and aggregated like FAISS's hits."""
    try:
        import lancedb
        import pyarrow as pa
    except ImportError:
        return None
    n, m, d = trajs.shape
    path = OUT / "lancedb"
    shutil.rmtree(path, ignore_errors=True)
    db = lancedb.connect(str(path))
    flat = trajs.reshape(-1, d)
    t0 = time.perf_counter()
    vectors = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), d)
    table = db.create_table("c", pa.table({"vid": np.arange(len(flat)), "vector": vectors}))
    table.create_index(metric="dot", num_partitions=int(4 * np.sqrt(len(flat))), num_sub_vectors=16)
    build = time.perf_counter() - t0
    lat, got = [], []
    for q in queries:
        t0 = time.perf_counter()
        best: dict[int, np.ndarray] = {}
        floors = []
        for a, view in enumerate(q):
            hits = table.search(view).distance_type("dot").limit(512).nprobes(32).refine_factor(2).to_arrow()
            vids = hits["vid"].to_numpy()
            sims = flat[vids] @ view  # the refined hits' similarities, from the raw vectors
            floors.append(sims.min())
            for vid, s in zip(vids // m, sims):
                row = best.setdefault(int(vid), np.full(len(q), -np.inf))
                row[a] = max(row[a], s)
        floors = np.array(floors)
        scores = {k: np.where(np.isfinite(v), v, floors).mean() for k, v in best.items()}
        lat.append(time.perf_counter() - t0)
        got.append(set(sorted(scores, key=lambda k: -scores[k])[:256]))  # its shortlist, as FAISS's
    disk = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    shutil.rmtree(path, ignore_errors=True)
    recall = float(np.mean([len(a & b) / 10 for a, b in zip(got, exact_top)]))
    return {
        "build_s": build,
        "one_p50_ms": 1e3 * np.percentile(lat, 50),
        "one_p99_ms": 1e3 * np.percentile(lat, 99),
        "recall_at_10": recall,
        "bytes_per_traj_disk": disk / n,
    }


def _cost_part(settings: dict | None) -> str:
    return "cost" + ("_" + ",".join(f"{k}={v}" for k, v in sorted(settings.items())) if settings else "")


# ---------------------------------------------------------------- report
def _save(part: str, data: dict) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{part}.json").write_text(json.dumps(data, indent=2, default=float))


def _load(part: str) -> dict | None:
    path = OUT / f"{part}.json"
    return json.loads(path.read_text()) if path.exists() else None


def report() -> None:
    quality_rows, cost_rows, embed_row = _load("quality"), _load("cost"), _load("embed")
    variants = {p.stem: json.loads(p.read_text()) for p in sorted(OUT.glob("cost_*.json"))}
    if quality_rows:
        cols = ["trajectories in the test memory", "protocol", "stage-1 top-1 same scene", "stage-1 recall@8"]
        cols += ["MART top-1 same scene", "SR PA", "SR RAP", "SR Scene encoder", "SR MART"]
        print("| " + " | ".join(cols) + " |\n" + "|---" * len(cols) + "|")
        for d, row in quality_rows.items():
            for p in ("with_own", "novel_task"):
                r = row[p]
                s1 = r["Scene encoder"]
                cells = [f"{row['trajectories']:,} (+{int(d):,})", p, s1["top1_same_scene"], s1["recall_at_8"]]
                cells += [r["MART"]["top1_same_scene"], r["PA"]["sr"], r["RAP"]["sr"], s1["sr"], r["MART"]["sr"]]
                print("| " + " | ".join(c if isinstance(c, str) else f"{c:.3f}" for c in cells) + " |")
    for name, rows in ({"cost": cost_rows} | variants).items():
        if rows:
            print(f"\n{name}: " + json.dumps({k: v for k, v in next(iter(rows.values())).get("settings", {}).items()}))
            _cost_table(rows)
    if embed_row:
        one, two = embed_row["1"]["trajectories_per_s"], embed_row["2"]["trajectories_per_s"]
        n = embed_row["n"]
        print(f"\nembedding {n:,} trajectories with Ray Data: 1 actor {one:.1f} traj/s, 2 actors {two:.1f}: {two / one:.2f}x")
    _plot(quality_rows, cost_rows)


def _cost_table(cost_rows: dict) -> None:
    if cost_rows:
        cols = ["trajectories", "build s", "one query p50 / p99 ms", "batch of 64 p50 / p99 ms", "exact scan p50 ms"]
        cols += [
            "recall@10 (in the 256 re-scored)",
            "raw top-10 overlap",
            "index B/traj in memory",
            "B/traj on disk (index + entries)",
        ]
        print("\n| " + " | ".join(cols) + " |\n" + "|---" * len(cols) + "|")
        for n, r in cost_rows.items():
            disk = sum(r["bytes_per_traj_disk"].values())
            cells = [f"{int(n):,}", f"{r['build_s']:.1f}", f"{r['one_p50_ms']:.2f} / {r['one_p99_ms']:.2f}"]
            cells += [f"{r['batch64_p50_ms']:.1f} / {r['batch64_p99_ms']:.1f}", f"{r['exact_one_p50_ms']:.1f}"]
            cells += [
                f"{r['recall_at_10']:.3f}",
                f"{r['raw_recall_at_10']:.3f}",
                f"{r['bytes_per_traj_index_memory']:.0f}",
                f"{disk:.0f}",
            ]
            print("| " + " | ".join(cells) + " |")
            if r.get("lancedb"):
                lance = r["lancedb"]
                cells = [
                    f"{int(n):,} LanceDB",
                    f"{lance['build_s']:.1f}",
                    f"{lance['one_p50_ms']:.2f} / {lance['one_p99_ms']:.2f}",
                ]
                cells += ["-", "-", f"{lance['recall_at_10']:.3f}", "-", "-", f"{lance['bytes_per_traj_disk']:.0f}"]
                print("| " + " | ".join(cells) + " |")


def _plot(quality_rows, cost_rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    if quality_rows:
        xs = [row["trajectories"] for row in quality_rows.values()]
        ax = axes[0]
        for m, style in (("MART", "o-"), ("RAP", "s--"), ("Scene encoder", "^-"), ("PA", "k:")):
            ax.plot(xs, [row["novel_task"][m]["sr"] for row in quality_rows.values()], style, label=m)
        top1 = [row["novel_task"]["Scene encoder"]["top1_same_scene"] for row in quality_rows.values()]
        ax.plot(xs, top1, "g-.", label="stage 1 top-1 same scene")
        ax.set_xscale("log")
        ax.set_xlabel("trajectories in the test memory")
        ax.set_title("novel_task: SR and stage 1 with distractor homes")
        ax.legend(fontsize=8)
    if cost_rows:
        ns = [int(n) for n in cost_rows]
        ax = axes[1]
        ax.plot(ns, [r["one_p99_ms"] for r in cost_rows.values()], "o-", label="FAISS one query p99")
        ax.plot(ns, [r["exact_one_p50_ms"] for r in cost_rows.values()], "s--", label="exact scan p50")
        ax.axhline(20, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("trajectories")
        ax.set_ylabel("ms")
        ax.set_title("query latency (2 cores)")
        ax.legend(fontsize=8)
        ax = axes[2]
        ax.plot(ns, [r["recall_at_10"] for r in cost_rows.values()], "o-", label="recall@10 vs exact")
        ax.axhline(0.95, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_ylim(0.8, 1.0)
        ax2 = ax.twinx()
        ax2.plot(ns, [r["bytes_per_traj_index_memory"] for r in cost_rows.values()], "r^--", label="index bytes/trajectory")
        ax2.set_ylabel("bytes per trajectory", color="r")
        ax.set_xlabel("trajectories")
        ax.set_title("recall@10 and index size")
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(OUT / "memory_scale.png", dpi=110)
    print(f"\nplot: {OUT / 'memory_scale.png'}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("part", choices=["quality", "stage1", "pooling", "embed", "cost", "report"])
    p.add_argument("--run", type=Path, help="a finished default pipeline's output_dir (every part but report)")
    p.add_argument("--distractors", type=Path, help="a build-memory output of other homes (quality, stage1, embed, cost)")
    p.add_argument("--sizes", default=None, help="quality: distractors (0,2000,20000); cost: trajectories (1000,...,1000000)")
    p.add_argument("--n", type=int, default=4000, help="embed: trajectories")
    p.add_argument("--methods", default=",".join(METHODS), help="quality: the methods evaluated (PA gives o_1)")
    p.add_argument("--no-lancedb", action="store_true", help="cost: skip the LanceDB comparison")
    p.add_argument("--encoder", type=Path, default=None, help="cost, stage1: embed with this encoder, not the run's")
    p.add_argument("--tag", default="", help="stage1: a suffix for its folders and JSON (another encoder)")
    p.add_argument("--index", nargs="*", default=[], help="cost: IndexConfig fields (key=value), e.g. rescore=1024")
    a = p.parse_args()
    import yaml
    from inputs import DISTRACTORS, PIPELINE, require

    if a.part != "report":
        if a.run is None:
            p.error(f"{a.part} needs --run RUN (a finished pipeline: {PIPELINE})")
        require(*((a.run / f, PIPELINE) for f in ("memory/test.parquet", "scene_encoder/scene_encoder.json")))
    if a.part in ("quality", "stage1", "embed", "cost"):
        if a.distractors is None:
            p.error(f"{a.part} needs --distractors DIR (other homes: {DISTRACTORS})")
        require((a.distractors, DISTRACTORS))

    sizes = [int(float(s)) for s in a.sizes.split(",")] if a.sizes else None
    if a.part == "quality":
        quality(a.run, a.distractors, sizes or [0, 2000, 20000], a.methods.split(","))
    elif a.part == "stage1":
        stage1(a.run, a.distractors, sizes or [0, 2000, 20000], a.encoder, a.tag)
    elif a.part == "pooling":
        pooling(a.run)
    elif a.part == "embed":
        embed(a.distractors, a.run, a.n)
    elif a.part == "cost":
        settings = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.index)}
        cost(
            a.run,
            a.distractors,
            sizes or [1000, 10_000, 100_000, 1_000_000],
            lancedb=not a.no_lancedb,
            settings=settings,
            encoder=a.encoder,
        )
    else:
        report()


if __name__ == "__main__":
    main()
