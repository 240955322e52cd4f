"""Stage 1's memory index: online growth and deletion against a rebuild, FAISS against exact
search, persistence, and the Ray Data job on the default benchmark's test memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mart_dist.config import IndexConfig
from mart_dist.errors import InputError
from mart_dist.retrieval.stage1.index import MemoryIndex, late_interaction_scores, summarise, summarise_query

DIM, M = 16, 4


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _memory(n: int, scenes: int, seed: int = 0):
    """``n`` trajectories of ``scenes`` homes: each home a direction, each trajectory's centroids near it."""
    rng = np.random.default_rng(seed)
    homes = _unit(rng.normal(size=(scenes, DIM)))
    scene = rng.integers(0, scenes, n)
    cents = _unit(homes[scene][:, None, :] + 0.6 * rng.normal(size=(n, M, DIM)))
    entries = [{"traj_id": f"t{k:05d}", "task_id": f"task{k}", "scene_id": f"s{scene[k]}", "split": "test"} for k in range(n)]
    return entries, cents


def _queries(k: int, seed: int = 1):
    return _unit(np.random.default_rng(seed).normal(size=(k, 4, DIM)))


def _results(index: MemoryIndex, queries, k: int = 10):
    return [index.search(q, k) for q in queries]


def _build(entries, cents, **kw) -> MemoryIndex:
    index = MemoryIndex(DIM, IndexConfig(per_trajectory=M, **kw))
    index.add(entries, cents)
    return index


def test_summarise_keeps_m_unit_centroids_deterministically():
    views = _unit(np.random.default_rng(0).normal(size=(40, DIM)))
    c = summarise(views, M)
    assert c.shape == (M, DIM) and np.allclose(np.linalg.norm(c, axis=1), 1, atol=1e-5)
    assert np.array_equal(c, summarise(views, M))
    few = summarise(views[:2], M)  # fewer views than centroids: the views themselves, the max unchanged
    assert np.allclose(late_interaction_scores(views[:3], few[None]), late_interaction_scores(views[:3], views[None, :2]))


OPS = st.one_of(st.tuples(st.just("add"), st.integers(1, 30)), st.tuples(st.just("drop"), st.integers(0, 7)))


@settings(max_examples=40, deadline=None)
@given(st.lists(OPS, max_size=8))
def test_exact_index_after_appends_and_deletes_equals_a_rebuild(ops):
    """Any sequence of appends (new trajectories) and deletions (a home, by scene) searches exactly
    like an index built once on what is left, with each id once."""
    entries, cents = _memory(200, 8)
    index, alive, nxt = MemoryIndex(DIM, IndexConfig(per_trajectory=M)), [], 0
    for op, arg in ops:
        if op == "add":
            rows = list(range(nxt, min(nxt + arg, len(entries))))
            nxt += len(rows)
            index.add([entries[r] for r in rows], cents[rows])
            alive += rows
        else:
            removed = index.remove(scene_id=f"s{arg}")
            assert removed == sum(entries[r]["scene_id"] == f"s{arg}" for r in alive)
            alive = [r for r in alive if entries[r]["scene_id"] != f"s{arg}"]
    assert sorted(index.ids) == sorted(entries[r]["traj_id"] for r in alive) and len(set(index.ids)) == len(index)
    if alive:
        rebuilt = _build([entries[r] for r in alive], cents[alive])
        assert _results(index, _queries(5)) == _results(rebuilt, _queries(5))


def test_an_id_is_indexed_once():
    entries, cents = _memory(20, 3)
    index = _build(entries, cents)
    with pytest.raises(InputError, match="already indexed or repeated"):
        index.add(entries[:1], cents[:1])
    with pytest.raises(InputError, match="already indexed or repeated"):
        MemoryIndex(DIM, IndexConfig(per_trajectory=M)).add([entries[0], entries[0]], cents[:2])
    with pytest.raises(InputError, match="shape"):
        index.add([{**entries[0], "traj_id": "new"}], cents[:1, :2])


def test_faiss_without_approximation_ranks_exactly_like_the_exact_scan():
    """IVF over raw vectors, every list probed, every centroid returned: the candidate score is
    then exact, so the rankings equal the exact scan's (ids, order and scores)."""
    entries, cents = _memory(300, 12)
    exact = _build(entries, cents)
    flat = _build(entries, cents, exact_below=0, factory="IVF{nlist},Flat", nprobe=10_000, fanout=300 * M, rescore=0)
    assert exact.mode == "exact" and flat.mode == "faiss"
    for a, b in zip(_results(exact, _queries(20), 300), _results(flat, _queries(20), 300)):
        assert [i for i, _ in a] == [i for i, _ in b]
        assert np.allclose([s for _, s in a], [s for _, s in b], atol=1e-5)


def test_a_summarised_query_probes_with_its_centroids_weighted_by_their_shares():
    """query_vectors: the first pass asks with k-means centroids of the query's vectors, each
    weighted by the share of vectors nearest it; every list probed and every centroid returned,
    a trajectory's score is then exactly sum_c w_c max_j <c, c_rj>."""
    q = _unit(np.random.default_rng(3).normal(size=(12, DIM)))
    same, w = summarise_query(q, 0)
    assert same is q and np.allclose(w, 1 / 12)
    probe, w = summarise_query(q, 3)
    assert probe.shape == (3, DIM) and w.sum() == pytest.approx(1) and (w > 0).all()
    entries, cents = _memory(200, 8)
    flat = _build(
        entries, cents, exact_below=0, factory="IVF{nlist},Flat", nprobe=10_000, fanout=200 * M, query_vectors=3, rescore=0
    )
    got = dict(flat.search(q, 200))
    want = (np.einsum("cd,tjd->tcj", probe, cents).max(-1) * w).sum(-1)
    assert np.allclose([got[e["traj_id"]] for e in entries], want, atol=1e-5)


def test_a_view_that_missed_a_trajectory_counts_its_last_similarity():
    """Few hits a query vector: a trajectory's first-pass score is the mean over the vectors of
    its best reached centroid, or of the vector's floor (its last hit) where it was not reached;
    the candidates are the trajectories some vector reached."""
    entries, cents = _memory(300, 12)
    index = _build(entries, cents, exact_below=0, factory="IVF{nlist},Flat", nprobe=10_000, fanout=40, rescore=0)
    for q in _queries(5):
        sims = np.einsum("ad,td->at", q, cents.reshape(-1, DIM))  # every query vector against every centroid
        hit = np.argsort(-sims, axis=1)[:, :40]
        floor = np.take_along_axis(sims, hit[:, -1:], 1)[:, 0]
        reached = np.unique(hit // M)
        best = np.tile(floor[:, None], (1, len(reached)))
        for a in range(len(q)):
            for v in hit[a]:
                col = np.searchsorted(reached, v // M)
                best[a, col] = max(best[a, col], sims[a, v])
        want = dict(zip((entries[t]["traj_id"] for t in reached), best.mean(0)))
        got = dict(index.search(q, 300))
        assert set(got) == set(want)
        assert np.allclose([got[i] for i in want], list(want.values()), atol=1e-5)


def test_the_second_pass_scores_reached_trajectories_on_their_own_centroids():
    """A coarse first pass (PQ, few hits a view) with a second pass on lossless codes (SQfp16):
    every trajectory it returns carries its exact s~, so its order is the exact scan's on them,
    and it finds at least as much of the exact top-10 as the first pass alone."""
    entries, cents = _memory(800, 30)
    exact = _build(entries, cents)
    coarse = dict(exact_below=0, factory="IVF{nlist},PQ4np", fanout=64)
    first = _build(entries, cents, **coarse, rescore=0)
    second = _build(entries, cents, **coarse, rescore=200, rescore_codes="SQfp16")
    found = {"first": 0, "second": 0}
    for q in _queries(20):
        want = {i for i, _ in exact.search(q, 10)}
        ranked = second.search(q, 50)
        assert len(ranked) == 50
        scores = dict(exact.search(q, 800))
        assert np.allclose([s for _, s in ranked], [scores[i] for i, _ in ranked], atol=1e-3)
        found["first"] += len(want & {i for i, _ in first.search(q, 50)})
        found["second"] += len(want & {i for i, _ in ranked})
    assert found["second"] >= found["first"] and found["second"] >= 0.9 * 200


def test_the_second_passs_codes_follow_appends_deletes_and_a_reload(tmp_path):
    entries, cents = _memory(600, 20)
    index = _build(entries[:400], cents[:400], exact_below=0, rescore=100, rescore_codes="SQfp16")
    index.add(entries[400:], cents[400:])
    index.remove(scene_id="s3")
    assert index.codes.shape[0] == len(index) == index.faiss.ntotal // M
    index.save(tmp_path / "ix")
    loaded = MemoryIndex.load(tmp_path / "ix")
    assert _results(loaded, _queries(5)) == _results(index, _queries(5))
    for k in (0, 450, 599):  # its own centroids as the query: first, with the score 1
        if entries[k]["scene_id"] != "s3":
            top = loaded.search(cents[k], 1)[0]
            assert top[0] == entries[k]["traj_id"] and top[1] == pytest.approx(1.0, abs=1e-3)


def test_faiss_append_and_delete_keep_ids_and_find_what_was_added():
    entries, cents = _memory(600, 20)
    index = _build(entries[:400], cents[:400], exact_below=0)
    index.add(entries[400:], cents[400:])  # appended without retraining
    assert index.mode == "faiss" and len(index) == 600 and index.faiss.ntotal == 600 * M
    for k in (0, 450, 599):  # a trajectory's own centroids as the query: it comes first
        assert index.search(cents[k], 1)[0][0] == entries[k]["traj_id"]
    gone = index.remove(scene_id="s3")
    assert gone == sum(e["scene_id"] == "s3" for e in entries) and index.faiss.ntotal == len(index) * M
    left = {e["traj_id"] for e in entries if e["scene_id"] != "s3"}
    for q in _queries(10):
        found = [i for i, _ in index.search(q, 50)]
        assert len(found) == len(set(found)) and set(found) <= left


def test_an_exact_index_that_outgrows_the_threshold_moves_to_faiss():
    entries, cents = _memory(300, 10)
    index = _build(entries[:100], cents[:100], exact_below=250)
    assert index.mode == "exact"
    index.add(entries[100:], cents[100:])
    assert index.mode == "faiss" and index.faiss.ntotal == 300 * M
    assert index.search(cents[42], 1)[0][0] == entries[42]["traj_id"]


@pytest.mark.parametrize("exact_below", [50_000, 0], ids=["exact", "faiss"])
def test_a_saved_index_loads_to_the_same_results(tmp_path, exact_below):
    entries, cents = _memory(300, 10)
    index = _build(entries, cents, exact_below=exact_below)
    index.remove(["t00007"])
    index.save(tmp_path / "ix")
    loaded = MemoryIndex.load(tmp_path / "ix")
    assert loaded.mode == index.mode and loaded.ids == index.ids and loaded.next_key == index.next_key
    assert _results(loaded, _queries(5)) == _results(index, _queries(5))
    loaded.add([{**entries[7], "traj_id": "again"}], cents[7:8])  # keys continue: no FAISS id reused
    assert loaded.search(cents[7], 1)[0][0] == "again"


def test_excluded_ids_never_come_back():
    entries, cents = _memory(100, 5)
    index = _build(entries, cents)
    hits = index.search(cents[3], 10, exclude={"t00003"})
    assert "t00003" not in {i for i, _ in hits} and len(hits) == 10


@pytest.fixture(scope="module")
def default_test_memory(tmp_path_factory, ray_local):
    """The default benchmark's test memory (40 homes x 4 tasks, images kept) and an untrained encoder."""
    import torch
    from conftest import untrained_scene_encoder

    from mart_dist.config import BenchmarkConfig, BuildMemoryConfig, RayConfig
    from mart_dist.jobs.build_memory import build_memory

    out = tmp_path_factory.mktemp("default_memory")
    bench = BenchmarkConfig(train_scenes=1, test_scenes=40)  # the test split does not depend on the train split's size
    build_memory(BuildMemoryConfig(output_dir=out, benchmark=bench, ray=RayConfig(num_actors=2), store_images=True))
    torch.manual_seed(0)
    return out, untrained_scene_encoder(out / "encoder")


def _index_cfg(memory, encoder, in_process_below=0, **index):
    """The job's config on ``memory``; Ray Data embeds unless ``in_process_below`` says otherwise."""
    from mart_dist.config import IndexConfig, IndexMemoryConfig

    return IndexMemoryConfig(
        memory_dir=memory, scene_encoder=encoder, splits=["test"], index=IndexConfig(**index), workers=2,
        in_process_below=in_process_below,
    )  # fmt: skip


def _stage1_rankings(retriever, memory):
    from test_scene_encoder import _task_of

    from mart_dist.images import decode_png
    from mart_dist.retrieval.actors import protocol_candidates
    from mart_dist.retrieval.retrievers import Query

    out = {}
    for traj in memory:
        task = _task_of(traj)
        query = Query(task, "", decode_png(traj.steps[0].image))
        for protocol in ("with_own", "novel_task"):
            out[(traj.task_id, protocol)] = retriever.rank(query, protocol_candidates(protocol, task, memory))
    return out


def test_index_memory_job_grows_and_shrinks_with_the_memory(default_test_memory):
    """Built with Ray Data on 2 actors; a home deleted from the memory leaves the index on the next
    run, and when it comes back only its trajectories are embedded; the result searches like the
    first build, each id once."""
    from mart_dist import schemas
    from mart_dist.jobs.index_memory import index_memory, index_path

    memory_dir, encoder = default_test_memory
    first = index_memory(_index_cfg(memory_dir, encoder))[0]
    assert (first["trajectories"], first["added"], first["mode"]) == (160, 160, "exact")
    built = MemoryIndex.load(index_path(memory_dir, "test"))
    path = memory_dir / "memory" / "test.parquet"
    table = schemas.read_table("memory", path)
    gone = table.column("scene_id")[0].as_py()
    keep = [s != gone for s in table.column("scene_id").to_pylist()]
    schemas.write_table("memory", table.filter(keep), path)
    shrunk = index_memory(_index_cfg(memory_dir, encoder))[0]
    assert (shrunk["trajectories"], shrunk["added"], shrunk["removed"]) == (160 - 4, 0, 4)
    assert gone not in MemoryIndex.load(index_path(memory_dir, "test")).entries["scene_id"]
    schemas.write_table("memory", table, path)
    grown = index_memory(_index_cfg(memory_dir, encoder))[0]
    assert (grown["trajectories"], grown["added"], grown["removed"]) == (160, 4, 0)
    again = MemoryIndex.load(index_path(memory_dir, "test"))
    assert sorted(again.ids) == sorted(built.ids) and len(set(again.ids)) == 160
    queries = [built.centroids[k] for k in range(0, 160, 7)]
    assert [built.search(q, 20) for q in queries] == [again.search(q, 20) for q in queries]
    assert index_memory(_index_cfg(memory_dir, encoder))[0]["added"] == 0  # nothing new: nothing embedded


def test_a_small_memory_is_embedded_in_process_into_the_index_ray_data_builds(default_test_memory, tmp_path, monkeypatch):
    """Under ``in_process_below`` the job embeds in the driver's process (no Ray Data dataset is
    made) with the same function and batches: the same index, bitwise; torch's threads restored."""
    import shutil

    import ray.data
    import torch

    from mart_dist.jobs.index_memory import index_memory, index_path

    memory_dir, encoder = default_test_memory
    here, there = tmp_path / "here", tmp_path / "there"
    for root in (here, there):
        (root / "memory").mkdir(parents=True)
        shutil.copy(memory_dir / "memory" / "test.parquet", root / "memory")
    ray_data = index_memory(_index_cfg(there, encoder))  # 160 trajectories, in_process_below 0
    threads = torch.get_num_threads()
    monkeypatch.setattr(ray.data, "read_parquet", lambda *a, **k: pytest.fail("Ray Data used for 160 trajectories"))
    small = index_memory(_index_cfg(here, encoder, in_process_below=161))
    assert torch.get_num_threads() == threads and small[0]["added"] == ray_data[0]["added"] == 160
    a, b = MemoryIndex.load(index_path(there, "test")), MemoryIndex.load(index_path(here, "test"))
    assert a.ids == b.ids and a.entries == b.entries and np.array_equal(a.centroids, b.centroids)


def test_at_the_default_size_the_faiss_index_ranks_like_exact_search(default_test_memory):
    """On the default benchmark's 160 test trajectories: (1) FAISS over raw centroids, nothing
    approximated, gives the exact scan's rankings; (2) stage 1 through a FAISS index with the
    default settings ranks both protocols exactly as stage 1 without an index."""
    from mart_dist import schemas
    from mart_dist.images import decode_png
    from mart_dist.records import Trajectory
    from mart_dist.retrieval.stage1.encoder import SceneEncoderRetriever, load_stage1
    from mart_dist.retrieval.stage1.index import ENTRY_FIELDS

    memory_dir, encoder = default_test_memory
    memory = schemas.read_records("memory", memory_dir / "memory" / "test.parquet", Trajectory)
    embedder = load_stage1(encoder)
    cents = np.stack([summarise(s.numpy(), 4) for s in embedder.memory(memory)])
    entries = [{f: getattr(t, f) for f in ENTRY_FIELDS} for t in memory]
    exact = MemoryIndex(cents.shape[-1])
    exact.add(entries, cents)
    flat = MemoryIndex(
        cents.shape[-1],
        IndexConfig(exact_below=0, factory="IVF{nlist},Flat", nprobe=10_000, fanout=10_000, query_vectors=0, rescore=0),
    )
    flat.add(entries, cents)
    queries = [embedder.query(decode_png(t.steps[0].image)).numpy() for t in memory]
    for q in queries:  # float32 sums in another order: the same ranking up to ties within 1e-5
        a, b = dict(exact.search(q, 160)), flat.search(q, 160)
        assert {i for i, _ in b} == set(a) and all(abs(a[i] - s) < 1e-5 for i, s in b)
        in_b_order = [a[i] for i, _ in b]
        assert all(y <= x + 1e-5 for x, y in zip(in_b_order, in_b_order[1:]))
    faiss_default = MemoryIndex(cents.shape[-1], IndexConfig(exact_below=0))
    faiss_default.add(entries, cents)
    assert faiss_default.mode == "faiss"
    plain = _stage1_rankings(SceneEncoderRetriever(embedder), memory)
    assert _stage1_rankings(SceneEncoderRetriever(embedder, faiss_default, 256), memory) == plain
    # a memory larger than the shortlist: the index picks 32, late interaction scores them as before
    shortlisted = _stage1_rankings(SceneEncoderRetriever(embedder, faiss_default, 32), memory)
    for (task_id, protocol), ranking in shortlisted.items():
        full = dict(plain[(task_id, protocol)])
        assert len(ranking) == 32 and all(abs(full[i] - s) < 1e-6 for i, s in ranking)
        if protocol == "novel_task":
            assert not any(i.startswith(task_id + "-") for i, _ in ranking)


@pytest.mark.slow
def test_index_memory_on_two_nodes_survives_the_worker_node_and_builds_the_one_node_index(default_test_memory, tmp_path):
    """On a 2-node cluster of 1 CPU each, the worker node removed while an embedding task runs on
    it: the job finishes on the head node, and its index is the one a single process builds."""
    import shutil

    from node_loss import run_drill

    from mart_dist.jobs.index_memory import index_memory, index_path

    memory_dir, encoder = default_test_memory
    one, two = tmp_path / "one", tmp_path / "two"
    for root in (one, two):
        (root / "memory").mkdir(parents=True)
        shutil.copy(memory_dir / "memory" / "test.parquet", root / "memory")
    index_memory(_index_cfg(one, encoder, in_process_below=1000).model_copy(update={"batch_size": 4}))  # in-process
    cfg = _index_cfg(two, encoder).model_copy(update={"batch_size": 4}).model_dump(mode="json")
    drill = run_drill("index-memory", cfg, "busy:MapBatches(embed_centroids)*", tmp_path, node_returns=False)
    assert drill["rc"] == 0 and any(p.startswith("ray::MapBatches(embed_centroids)") for p in drill["lost"]), drill
    a, b = MemoryIndex.load(index_path(one, "test")), MemoryIndex.load(index_path(two, "test"))
    assert a.ids == b.ids and len(a) == 160 and a.entries == b.entries
    assert np.array_equal(a.centroids, b.centroids)  # same batches, same float sums
