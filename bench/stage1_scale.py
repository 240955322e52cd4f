"""Stage 1 as the memory grows, exact against the index: which error is the encoder's, which the index's.

    python bench/stage1_scale.py RUN DISTRACTORS OUT [--sizes 0,2000,20000] [--sr PIPELINE] [--no-index | --index-sizes S]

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
* idf (a lever): each query descriptor weighted by the inverse document frequency of its visual
  word (k-means of the store's descriptors) among the candidates;
* hubness (a lever, with ``--background``): each trajectory's score minus its mean score with
  its 10 best-matching start panoramas of 256 generated homes of their own (CSLS);
* contrast (a lever): each query view's best-match scores standardised over the candidates
  before the mean (a view that matches everywhere stops dominating).

Every row also splits top-1 by whether a sibling of the query entered its start room (the
generator's room facts, for the split only), and gives recall@8, @16 and @32: what a re-ranker of
that many candidates could gain over top-1. ``--asmk`` adds the aggregated-kernel levers
(:data:`ASMK`, ``mart_dist/retrieval/stage1/asmk.py``); ``--split train`` takes the train
trajectories as queries and memory, to choose levers on validation, never on the test split.
With ``--sr PIPELINE`` (a finished default
pipeline on the same benchmark) each size with distractors is also evaluated: ``mart evaluate``
with the pipeline's settings on ``OUT/d<size>/``'s index, PA, Scene encoder and MART on both
protocols (at 0 the pipeline's own evaluation). 100,000 distractors: ``DISTRACTORS`` from
``mart build-memory --config jobs/build_memory_100k.yaml`` (other seeds: no test home).

Prints each size's row, writes ``OUT/stage1_scale_<dtype>_shortlist<n>[_<encoder>].json`` and the
curve beside it (``.png``), and logs both to MLflow (``OUT/mlflow.db``, experiment stage1-scale).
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
RECALL_AT = (8, 16, 32)  # recall@k of each ranking (a re-ranker's room at k: recall@k - top-1)
DEPTH = max(RECALL_AT)
SHORTLIST = 256  # the index's candidates per query (evaluate's default)
METHODS = ["PA", "Scene encoder", "MART"]  # PA gives o_1 (the probe)
WORDS = 1024  # the idf lever's visual words
BACKGROUND = 256  # the hubness lever's background queries
VERIFY = 100  # spatial verification re-ranks exact late interaction's top 100


def _test_memory(run: Path, split: str = "test") -> list:
    from mart_dist import schemas
    from mart_dist.records import Trajectory

    return schemas.read_records("memory", run / "memory" / f"{split}.parquet", Trajectory)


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


def _batches(run: Path, distractors: Path, rows: np.ndarray, split: str = "test"):
    from mart_dist.records import Trajectory, from_row

    test = _test_memory(run, split)
    yield from (test[i : i + CHUNK] for i in range(0, len(test), CHUNK))
    for table in _distractor_tables(distractors, rows):
        yield [from_row(Trajectory, r) for r in table.to_pylist()]


def measure(
    run: Path,
    distractors: Path,
    sizes: list[int],
    encoder: Path,
    out: Path,
    dtype: str,
    shortlist: int = SHORTLIST,
    with_index: bool = True,
    pipeline: Path | None = None,
    background: Path | None = None,
    split: str = "test",
    asmk: list[str] = (),
    index_sizes: list[int] | None = None,
) -> dict:
    from mart_dist.images import decode_png
    from mart_dist.retrieval.quality import sibling_entered
    from mart_dist.retrieval.stage1.encoder import encoder_meta, load_stage1
    from mart_dist.retrieval.stage1.view_store import all_scores, build_store, chunks, home_first, top_k

    embedder = load_stage1(encoder)
    test = _test_memory(run, split)
    rows = _distractor_rows(distractors, max(sizes)) if max(sizes) else np.zeros(0, dtype=int)
    t0 = time.perf_counter()
    folder = out / (f"store_{dtype}" if split == "test" else f"store_{split}_{dtype}")
    store = build_store(embedder, _batches(run, distractors, rows, split), folder, encoder_meta(encoder)[1]["config_hash"], dtype)
    report = {"store_s": round(time.perf_counter() - t0, 1), "dtype": dtype, "sizes": {}}
    homes = {s: sum(t.scene_id == s for t in test) for s in {t.scene_id for t in test}}
    queries = [t for t in test if homes[t.scene_id] > 1]
    views = [embedder.query(decode_png(t.steps[0].image)) for t in queries]
    entered = np.array([sibling_entered(t, test) for t in queries])
    report["entered_share"] = float(entered.mean())
    t0 = time.perf_counter()
    scored = all_scores(store, views, [t.traj_id for t in queries], keep_maxima=True)
    ids, scores = scored.ids, scored.trajectories
    report["score_s"] = round(time.perf_counter() - t0, 1)
    hubs = _hub_scores(store, _background(background, embedder)) if background else None
    codebook = _codebook(store)
    words, n_views = [], []
    for c in chunks(store):  # one chunk in memory at a time: the store in float32 is ~17 GB at 20,000
        words += [np.unique(codebook.assign(v)[:, 0]) for v in c.sets]
        n_views += [len(v) for v in c.sets]
    n_views = np.array(n_views)
    query_words = [codebook.assign(v)[:, 0] for v in views]
    scene_of = dict(zip(ids, scored.scenes))
    shortlists = {
        d: [top_k(ids[: len(test) + d], scores[q, : len(test) + d], VERIFY, {t.traj_id}) for q, t in enumerate(queries)]
        for d in sizes
    }
    verified = _verify(
        store, views, [set().union(*(shortlists[d][q] for d in sizes)) for q in range(len(queries))], embedder.model.per_view
    )
    kernels = _asmk_levers(store, views, queries, [len(test) + d for d in sizes], asmk, embedder.model.per_view, report)
    for d in sizes:
        n = len(test) + d
        row = {"trajectories": n, "n_queries": len(queries)}
        use_index = with_index and n > shortlist and (index_sizes is None or d in index_sizes)
        index = _index(run, distractors, rows[:d], encoder, out / f"d{d}", queries, views, shortlist) if use_index else None
        contrast = [_contrast(scored.maxima[q][:n]) for q in range(len(queries))]
        weights = _idf(words, n, query_words)
        idf = [scored.maxima[q][:n] @ w / w.sum() for q, w in enumerate(weights)]
        ranked = {
            "exact": [top_k(ids[:n], scores[q, :n], DEPTH, {t.traj_id}) for q, t in enumerate(queries)],
            "contrast": [top_k(ids[:n], contrast[q], DEPTH, {t.traj_id}) for q, t in enumerate(queries)],
            "idf": [top_k(ids[:n], idf[q], DEPTH, {t.traj_id}) for q, t in enumerate(queries)],
            "homes": [home_first(scored, q, DEPTH, {t.traj_id}, n) for q, t in enumerate(queries)],
        }
        ranked.update({name: tops[n] for name, tops in kernels.items()})
        for j, name in enumerate(("views", "aligned")):  # sorted() is stable: ties keep exact's order
            ranked[f"{name}@{VERIFY}"] = [
                sorted(shortlists[d][q], key=lambda i: -verified[q][i][j])[:DEPTH] for q in range(len(queries))
            ]
        if hubs is not None:
            ranked["hubness"] = [top_k(ids[:n], scores[q, :n] - hubs[:n], DEPTH, {t.traj_id}) for q, t in enumerate(queries)]
        if index is not None:
            ranked["index"] = [top_k(ids[:n], scores[q, :n], DEPTH, {t.traj_id}, index[q]) for q, t in enumerate(queries)]
        for name, tops in ranked.items():
            hit = np.array([scene_of[top[0]] == t.scene_id for top, t in zip(tops, queries)])
            row[f"{name}.top1_same_scene"] = float(hit.mean())
            row[f"{name}.top1.entered"] = float(hit[entered].mean())
            row[f"{name}.top1.not_entered"] = float(hit[~entered].mean())
            for k in RECALL_AT:  # the room a re-ranker of the top k has: recall@k - top-1
                row[f"{name}.recall_at_{k}"] = float(
                    np.mean([any(scene_of[i] == t.scene_id for i in top[:k]) for top, t in zip(tops, queries)])
                )
        position = {i: j for j, i in enumerate(ids[:n])}
        wrong = [position[top[0]] for top, t in zip(ranked["exact"], queries) if scene_of[top[0]] != t.scene_id]
        row["views.median"] = float(np.median(n_views[:n]))  # a hub has many: does a wrong top-1?
        row["views.wrong_top1_median"] = float(np.median(n_views[wrong])) if wrong else float("nan")
        if pipeline is not None and (d == 0 or index is not None):
            row["sr"] = _success_rates(pipeline, out / f"d{d}", d, shortlist)
        report["sizes"][str(d)] = row
        print(json.dumps({d: row}), flush=True)
    return report


def _success_rates(pipeline: Path, root: Path, d: int, shortlist: int) -> dict:
    """SR of each method on both protocols with this memory: ``mart evaluate`` with the
    pipeline's evaluate settings (memory_scale's config) on the index of ``root``, its shortlist
    ``stage1_candidates``; at 0 distractors the pipeline's own evaluation, which is that same run
    (a memory of 160 is scored whole whatever the shortlist)."""
    import yaml

    if d == 0:
        results = json.loads((pipeline / "evaluation" / "results.json").read_text())
    else:
        from memory_scale import _evaluate_config  # the bench beside this one: one way to write it

        out = root / f"evaluation_shortlist{shortlist}"
        if not (out / "results.json").exists():
            cfg = yaml.safe_load(_evaluate_config(pipeline, root, METHODS).read_text())
            config = root / f"evaluate_shortlist{shortlist}.yaml"
            config.write_text(yaml.safe_dump({**cfg, "output_dir": str(out), "stage1_candidates": shortlist}))
            subprocess.run([sys.executable, "-m", "mart_dist", "evaluate", "--config", str(config)], check=True)
        results = json.loads((out / "results.json").read_text())
    return {p: {m: results[p][m]["sr"] for m in METHODS if m in results[p]} for p in ("novel_task", "with_own")}


def plot(report: dict, path: Path) -> Path:
    """The curve: stage 1's top-1 and recall@8 (exact and index) and SR against the distractors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["sizes"]
    xs = [int(d) for d in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, style, label in (
        ("exact.top1_same_scene", "o-", "top-1 same home, exact"),
        ("index.top1_same_scene", "o--", "top-1, index"),
        ("exact.recall_at_8", "s-", "recall@8, exact"),
        ("index.recall_at_8", "s--", "recall@8, index"),
        ("exact.top1.entered", "^:", "top-1 exact, a sibling entered the start room"),
        ("exact.top1.not_entered", "v:", "top-1 exact, no sibling entered it"),
        ("idf.top1_same_scene", "D-", "top-1, idf lever (exact)"),
    ):
        pts = [(x, r[key]) for x, r in zip(xs, rows.values()) if key in r]
        if pts:
            a.plot(*zip(*pts), style, label=label)
    a.set_xscale("symlog", linthresh=100)
    a.set(xlabel="distractor trajectories", ylim=(0, 1), title="stage 1, novel_task queries")
    a.legend(fontsize=7)
    for method, style in (("Scene encoder", "^-"), ("MART", "o-"), ("PA", "k:")):
        pts = [(x, r["sr"]["novel_task"][method]) for x, r in zip(xs, rows.values()) if "sr" in r]
        if pts:
            b.plot(*zip(*pts), style, label=method)
    b.set_xscale("symlog", linthresh=100)
    b.set(xlabel="distractor trajectories", ylabel="SR", title="novel_task SR (160 tasks x 5, through the index)")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def log_to_mlflow(report: dict, png: Path, out: Path, params: dict) -> str:
    """One run in experiment ``stage1-scale`` of ``OUT/mlflow.db`` (or MLFLOW_TRACKING_URI): each
    size a step of every metric, the curve as an artifact."""
    import mlflow

    from mart_dist.config import MlflowConfig
    from mart_dist.jobs.evaluate import metric_key
    from mart_dist.tracking import mlflow_run

    with mlflow_run(MlflowConfig(experiment="stage1-scale"), out, params, f"stage1-scale-{out.name}") as run:
        for d, row in report["sizes"].items():
            flat = {metric_key(k): v for k, v in row.items() if isinstance(v, float)}  # MLflow names take no @
            for p, srs in row.get("sr", {}).items():
                flat.update({metric_key(f"sr.{p}.{m}"): v for m, v in srs.items()})
            mlflow.log_metrics(flat, step=int(d))
        mlflow.log_artifact(str(png))
        return run.info.run_id


def _background(path: Path, embedder, n: int = BACKGROUND) -> list:
    """The start panoramas of the first ``n`` trajectories of generated homes at seeds of their
    own (pretrain-scene-encoder's distractor memory: no benchmark home, no distractor home)."""
    from mart_dist import schemas
    from mart_dist.images import decode_png
    from mart_dist.records import Trajectory

    trajs: list = []
    for f in sorted(path.glob("chunk-*/memory.parquet")):
        trajs += schemas.read_records("memory", f, Trajectory)
        if len(trajs) >= n:
            break
    if len(trajs) < n:
        raise SystemExit(f"error: {path}: {len(trajs)} background trajectories, {n} needed")
    return [embedder.query(decode_png(t.steps[0].image)) for t in trajs[:n]]


def _hub_scores(store: Path, background: list, k: int = 10) -> np.ndarray:
    """A lever against hubs (CSLS, Lample et al. 2018): each trajectory's mean score with its
    ``k`` best-matching background queries. A trajectory that matches any start panorama well (a
    long one, hundreds of views, or one of common looks) scores high against every query; ranked
    by its score minus this, it no longer does."""
    from mart_dist.retrieval.stage1.encoder import set_scores
    from mart_dist.retrieval.stage1.view_store import chunks

    columns = []
    for c in chunks(store):
        s = np.stack([set_scores(b, c.sets) for b in background])
        columns.append(np.sort(s, axis=0)[-k:].mean(0))
    return np.concatenate(columns)


def _codebook(store: Path, k: int = WORDS, every: int = 200, per_word: int | None = None):
    """Visual words (k-means of the store's descriptors, no labels) trained on every ``every``-th
    descriptor of the whole store (with ``per_word``: on about that many a word), or on more where
    that is too few for ``k`` words."""
    from mart_dist.retrieval.stage1.asmk import Codebook
    from mart_dist.retrieval.stage1.view_store import chunks

    total = sum(len(s) for c in chunks(store) for s in c.sets)
    every = 1 + total // (per_word * k) if per_word else every
    every = every if total >= every * 39 * k else max(1, total // (39 * k))
    return Codebook.train(np.concatenate([np.concatenate(c.sets)[::every] for c in chunks(store)]), k)


def _idf(words: list[np.ndarray], n: int, query_words: list[np.ndarray]) -> list[np.ndarray]:
    """A lever against burstiness: each query descriptor weighted by its visual word's inverse
    document frequency over the first ``n`` trajectories, log((n + 1) / (df + 1)): a grey wall or
    a door that every trajectory shows weighs little, a look few trajectories have weighs much.
    The memory's own content, no labels."""
    df = np.bincount(np.concatenate(words[:n]), minlength=WORDS)
    idf = np.log((n + 1) / (df + 1))
    return [idf[w] + 1e-6 for w in query_words]


# the aggregated-kernel levers (mart_dist/retrieval/stage1/asmk.py): name -> settings, item unit
ASMK = {
    "asmk_256": ({"words": 256}, "trajectory"),
    "asmk_256_alpha1_ma3": ({"words": 256, "alpha": 1.0, "multiple_assignment": 3}, "trajectory"),
    "asmk": ({"words": 1024}, "trajectory"),
    "asmk_alpha1": ({"words": 1024, "alpha": 1.0}, "trajectory"),
    "asmk_tau0.2": ({"words": 1024, "tau": 0.2}, "trajectory"),
    "asmk_no_idf": ({"words": 1024, "idf": False}, "trajectory"),
    "asmk_binary": ({"words": 1024, "binary": True}, "trajectory"),
    "asmk_ma3": ({"words": 1024, "multiple_assignment": 3}, "trajectory"),
    "asmk_image": ({"words": 1024}, "image"),
    "asmk_8k": ({"words": 8192}, "trajectory"),
    "asmk_8k_image": ({"words": 8192}, "image"),
}


def _images(views, per_view: int) -> list:
    """A trajectory's descriptors cut per image: the start panorama's 4 views, then one view per
    milestone frame (the embedded benchmark's first_observation: panorama)."""
    first = 4 * per_view
    if len(views) < first or (len(views) - first) % per_view:
        raise SystemExit(f"error: a trajectory of {len(views)} descriptors is not a panorama plus frames of {per_view}")
    return [views[:first], *(views[a : a + per_view] for a in range(first, len(views), per_view))]


def _asmk_levers(
    store: Path, views: list, queries: list, sizes: list[int], levers: list[str], per_view: int, report: dict
) -> dict:
    """Each lever's top 8 per query at each memory size (the store's first n trajectories): an
    inverted file grown chunk by chunk, every trajectory scored exactly over its aggregated
    kernel. One codebook per number of words, learned from about 64 descriptors a word drawn
    evenly from the whole store (the memory's own views, no labels), shared by the levers."""
    from mart_dist.retrieval.stage1.asmk import Codebook, InvertedFile, KernelSettings
    from mart_dist.retrieval.stage1.view_store import chunks

    out: dict[str, dict[int, list]] = {}
    books: dict[int, Codebook] = {}
    timings = report.setdefault("asmk_s", {})
    for name in levers:
        settings, unit = ASMK[name]
        k = settings["words"]
        t0 = time.perf_counter()
        if k not in books:
            books[k] = _codebook(store, k, per_word=64)
        ivf = InvertedFile(books[k], KernelSettings(**settings))
        out[name], n = {}, 0
        for c in chunks(store):
            for traj_id, v in zip(c.ids, c.sets):
                if n in sizes:
                    out[name][n] = [[i for i, _ in ivf.search(q.numpy(), DEPTH, {t.traj_id})] for q, t in zip(views, queries)]
                items = _images(v.numpy(), per_view) if unit == "image" else [v.numpy()]
                ivf.add([traj_id] * len(items), items)
                n += 1
        if n in sizes:
            out[name][n] = [[i for i, _ in ivf.search(q.numpy(), DEPTH, {t.traj_id})] for q, t in zip(views, queries)]
        timings[name] = {"seconds": round(time.perf_counter() - t0, 1), "bytes_per_trajectory": round(ivf.bytes_per_group())}
        print(json.dumps({name: timings[name]}), flush=True)
    return out


def _verify(store: Path, views: list, wanted: list[set[str]], per_view: int) -> list[dict[str, tuple[float, float]]]:
    """Spatial verification of each query's ``wanted`` trajectories (Philbin et al. 2007, at the
    granularity of a view): late interaction lets each of a query's 36 region descriptors take its
    best match from any of a trajectory's hundreds of views, so a long trajectory explains any
    panorama by chance. Here each query view must be explained by one view of the trajectory:

    * ``views``: per query view, its best candidate view by the mean over its 9 regions of each
      region's best match within that one view; the mean of that over the query's views;
    * ``aligned``: the same with each region compared only with the region at its own place in
      the candidate view (a view of the same wall from the same heading keeps its layout).

    Both are computed for the ``wanted`` ids only (one pass over the store)."""
    from mart_dist.retrieval.stage1.view_store import chunks

    out: list[dict[str, tuple[float, float]]] = [{} for _ in views]
    qs = [v.numpy() for v in views]
    for c in chunks(store):
        for q, want in enumerate(wanted):
            for traj_id, cand in zip(c.ids, c.sets):
                if traj_id in want:
                    out[q][traj_id] = _view_scores(qs[q], cand.numpy(), per_view)
    return out


def _view_scores(q: np.ndarray, c: np.ndarray, per_view: int) -> tuple[float, float]:
    s = (q @ c.T).reshape(len(q) // per_view, per_view, len(c) // per_view, per_view)  # query view, region, view, region
    views = s.max(-1).mean(1).max(-1).mean()
    aligned = np.einsum("vrjr->vrj", s).mean(1).max(-1).mean()
    return float(views), float(aligned)


def _contrast(maxima: np.ndarray) -> np.ndarray:
    """A lever against burstiness: each query view's best-match scores standardised over the
    candidates before they are averaged, so that a view every home matches (a grey wall, a door)
    weighs what a distinctive one does."""
    z = (maxima - maxima.mean(0)) / (maxima.std(0) + 1e-6)
    return z.mean(1)


def distracted_memory(run: Path, split: str, distractors: Path, rows: np.ndarray, encoder: Path, root: Path) -> None:
    """The run's ``split`` memory plus these distractor rows, written into ``root`` with the
    run's tasks and manifest, and indexed there by ``mart index-memory`` (as evaluate indexes)."""
    from mart_dist import schemas

    own = schemas.read_table("memory", run / "memory" / f"{split}.parquet")
    tables = [own, *(t.select(own.column_names) for t in _distractor_tables(distractors, rows))]
    schemas.write_batches("memory", iter(tables), root / "memory" / f"{split}.parquet")
    shutil.copytree(run / "tasks", root / "tasks", dirs_exist_ok=True)
    shutil.copy(run / "manifest.json", root / "manifest.json")
    cmd = [sys.executable, "-m", "mart_dist", "index-memory", "--config", "jobs/index_memory.yaml"]
    subprocess.run([*cmd, f"memory_dir={root}", f"scene_encoder={encoder}", f"splits=[{split}]"], check=True)


def _index(
    run: Path, distractors: Path, rows: np.ndarray, encoder: Path, root: Path, queries, views, shortlist: int = SHORTLIST
) -> list[set[str]]:
    """``mart index-memory`` of the test memory plus these distractors; each query's shortlist."""
    from mart_dist.retrieval.stage1.index import MemoryIndex

    if not (root / "index" / "test").exists():
        distracted_memory(run, "test", distractors, rows, encoder, root)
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
    p.add_argument("--no-index", action="store_true", help="exact and the levers only (another encoder's levers)")
    p.add_argument(
        "--sr",
        type=Path,
        default=None,
        metavar="PIPELINE",
        help="also SR at each size: mart evaluate with this finished pipeline's settings (its own evaluation at 0)",
    )
    p.add_argument(
        "--background",
        type=Path,
        default=None,
        help="the hubness lever's background homes: pretrain-scene-encoder's <cache_dir>/distractors/<hash>/",
    )
    p.add_argument("--index-sizes", default=None, help="the sizes that get the index (and --sr) too (default: every size)")
    p.add_argument("--split", default="test", help="whose trajectories are the queries: test, or train to choose levers on")
    p.add_argument("--asmk", default="", help=f"aggregated-kernel levers to add, comma-separated ({', '.join(ASMK)}, or all)")
    p.add_argument("--no-mlflow", action="store_true", help="no MLflow run (default: OUT/mlflow.db, experiment stage1-scale)")
    a = p.parse_args()
    encoder = a.encoder or a.run / "scene_encoder"
    needs = (
        (a.run / "memory" / "test.parquet", "mart build-memory (or mart pipeline) with output_dir RUN"),
        (encoder / "scene_encoder.json", "mart pretrain-scene-encoder with export_dir RUN/scene_encoder"),
        (a.distractors / "memory" / "train.parquet", "mart build-memory --config jobs/build_memory.yaml, 5,050 train scenes"),
    )
    if a.sr is not None:
        needs += ((a.sr / "stages" / "evaluate.json", "mart pipeline --config jobs/pipeline.yaml, output_dir PIPELINE"),)
    for path, command in needs:
        if not path.exists():
            print(f"error: {path}: missing (build it with {command})", file=sys.stderr)
            return 2
    a.out.mkdir(parents=True, exist_ok=True)
    sizes = [int(s) for s in a.sizes.split(",")]
    levers = list(ASMK) if a.asmk == "all" else [x for x in a.asmk.split(",") if x]
    unknown = [x for x in levers if x not in ASMK]
    if unknown:
        print(f"error: --asmk {','.join(unknown)}: no such lever (one of {', '.join(ASMK)})", file=sys.stderr)
        return 2
    report = measure(
        a.run,
        a.distractors,
        sizes,
        encoder,
        a.out,
        a.dtype,
        a.shortlist,
        not a.no_index,
        a.sr,
        a.background,
        a.split,
        levers,
        [int(s) for s in a.index_sizes.split(",")] if a.index_sizes else None,
    )
    name = f"stage1_scale_{a.dtype}_shortlist{a.shortlist}{'' if encoder == a.run / 'scene_encoder' else '_' + encoder.name}"
    name += "" if a.split == "test" else f"_{a.split}"
    name += "_asmk" if levers else ""
    (a.out / f"{name}.json").write_text(json.dumps(report, indent=2))
    png = plot(report, a.out / f"{name}.png")
    print(f"curve: {png}")
    if not a.no_mlflow:
        params = {"run": a.run, "distractors": a.distractors, "encoder": encoder, "sizes": a.sizes, "shortlist": a.shortlist}
        print(f"mlflow run: {log_to_mlflow(report, png, a.out, params)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
