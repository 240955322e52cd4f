"""Stage 1 of retrieval: the scene encoder, its pretraining stream, two-stage ranking, abstention."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mart_dist.config import BenchmarkConfig, PlanConfig, SceneEncoderConfig
from mart_dist.envs.babyai.benchmark import generate_benchmark
from mart_dist.retrieval.abstention import calibrate_threshold
from mart_dist.retrieval.quality import same_scene_quality
from mart_dist.retrieval.stage1.encoder import (
    META_FILE,
    SceneEmbedder,
    SceneEncoderRetriever,
    ViewEncoder,
    config_hash,
    info_nce,
    late_interaction,
    pad_sets,
    split_views,
)


def _layouts(tasks) -> set[str]:
    return {
        json.dumps({k: v for k, v in t.spec_dict.items() if k not in ("start_room", "subtasks")}, sort_keys=True) for t in tasks
    }


@pytest.mark.parametrize("benchmark_seed", [0, 1])
def test_pretraining_homes_share_no_layout_with_any_benchmark_split(benchmark_seed):
    """The encoder's stream (its first chunks and the held-out curve homes) is disjoint from the
    benchmark's train and test homes, at the default seed and at another."""
    from mart_dist.jobs.scene_encoder import chunk_config

    cfg = SceneEncoderConfig(benchmark=BenchmarkConfig(train_scenes=8, test_scenes=1), eval_scenes=8)
    bench = generate_benchmark(BenchmarkConfig(seed=benchmark_seed))
    benchmark_layouts = _layouts(bench["train"]) | _layouts(bench["test"])
    stream_layouts = set()
    for index in (0, 1, 2, "heldout"):
        stream_layouts |= _layouts(generate_benchmark(chunk_config(cfg, index))["train"])
    assert len(stream_layouts) >= 30 and len(benchmark_layouts) >= 80
    assert not stream_layouts & benchmark_layouts
    # and the stream's chunks are disjoint from each other and from the held-out homes
    first = _layouts(generate_benchmark(chunk_config(cfg, 0))["train"])
    heldout = _layouts(generate_benchmark(chunk_config(cfg, "heldout"))["train"])
    assert not first & heldout


@pytest.mark.parametrize("pipeline_file", ["jobs/pipeline.yaml", "jobs/pipeline_grey.yaml"])
def test_interaction_homes_share_no_layout_with_any_benchmark_split_or_the_encoder_stream(pipeline_file):
    """The generated homes the re-ranker's interaction is collected on (the shipped pipelines'
    pretrain section) are disjoint from the benchmark's train and test homes at seeds 0 and 1, and
    from the encoder's stream, whose homes stage 1 learned."""
    from mart_dist.config import load_config
    from mart_dist.jobs.pipeline import PipelineConfig, stage_configs
    from mart_dist.jobs.scene_encoder import chunk_config

    root = Path(__file__).resolve().parent.parent
    stages = stage_configs(load_config(root / pipeline_file, PipelineConfig))
    pre = stages["pretrain"]
    assert pre.labels == "interaction" and pre.benchmark.room_colours == stages["memory"].benchmark.room_colours
    homes = _layouts(generate_benchmark(pre.benchmark)["train"])
    assert len(homes) == pre.benchmark.train_scenes
    for seed in (0, 1):
        bench = generate_benchmark(stages["memory"].benchmark.model_copy(update={"seed": seed}))
        assert not homes & (_layouts(bench["train"]) | _layouts(bench["test"]))
    stream = set().union(*(_layouts(generate_benchmark(chunk_config(stages["encoder"], i))["train"]) for i in (0, 1, "heldout")))
    assert not homes & stream


def test_late_interaction_is_the_mean_of_best_matches():
    g = torch.Generator().manual_seed(0)
    q = [torch.nn.functional.normalize(torch.randn(n, 5, generator=g), dim=-1) for n in (4, 2)]
    r = [torch.nn.functional.normalize(torch.randn(n, 5, generator=g), dim=-1) for n in (3, 7, 1)]
    (qp, qm), (rp, rm) = pad_sets(q), pad_sets(r)
    got = late_interaction(qp, qm, rp, rm)
    for a, qa in enumerate(q):
        for b, rb in enumerate(r):
            want = float(np.mean([max(float(v @ w) for w in rb) for v in qa]))
            assert got[a, b].item() == pytest.approx(want, abs=1e-6)


def test_set_scores_equal_the_padded_late_interaction_bit_for_bit_whatever_else_is_scored():
    """Inference scores one query against ragged sets without padding: the numbers must be the
    padded form's exactly (memory-sized sets), and a set's score must not depend on which sets
    it is scored with, however few views they hold (the embedder memoises per trajectory)."""
    from mart_dist.retrieval.stage1.encoder import set_scores

    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(36, 64, generator=g), dim=-1)
    sets = [torch.nn.functional.normalize(torch.randn(n, 64, generator=g), dim=-1) for n in (45, 1260, 400, 90, 1, 2, 3, 7)]
    rp, rm = pad_sets(sets[:4])
    padded = late_interaction(q[None], torch.ones(1, 36, dtype=torch.bool), rp, rm)[0].double().numpy()
    whole = set_scores(q, sets)
    assert np.array_equal(whole[:4], padded)
    for chosen in ([7], [4, 5], [6, 4, 0], [5, 1, 7, 3], list(range(8))[::-1]):
        assert np.array_equal(set_scores(q, [sets[i] for i in chosen]), whole[chosen]), chosen


def test_info_nce_is_cross_entropy_with_the_diagonal_positive():
    s = torch.tensor([[0.9, 0.1, 0.3], [0.2, 0.8, -0.1]])  # 2 queries, 2 positives + 1 hard negative
    tau = 0.1
    rows = s.tolist()
    want = -np.mean([math.log(math.exp(rows[i][i] / tau) / sum(math.exp(v / tau) for v in rows[i])) for i in range(2)])
    assert info_nce(s, tau).item() == pytest.approx(want, rel=1e-4)


def test_split_views_cuts_a_panorama_into_its_headings_and_rejects_odd_sizes():
    pano = np.arange(112 * 112 * 3, dtype=np.int64).reshape(112, 112, 3).astype(np.uint8)
    views = split_views(pano, 56)
    assert len(views) == 4 and all(v.shape == (56, 56, 3) for v in views)
    assert (views[1] == pano[:56, 56:]).all() and (views[2] == pano[56:, :56]).all()
    from mart_dist.errors import InputError

    with pytest.raises(InputError, match="60x56"):
        split_views(np.zeros((56, 60, 3), np.uint8), 56)


def test_same_scene_quality_counts_top1_and_recall_and_skips_queries_with_nothing_to_find():
    scene_of_traj = {"a": "s1", "b": "s1", "c": "s2", "d": "s3"}
    scene_of_task = {"t1": "s1", "t2": "s2", "t3": "s9"}
    rankings = {
        ("t1", 0): [("c", 1.0), ("b", 0.5)],  # miss at 1, hit within 8
        ("t2", 0): [("c", 1.0)],  # hit
        ("t1", 1): [(None, 0.0), ("a", 0.2)],  # an abstention: a miss at rank 1, "a" found for recall
        ("t3", 0): [("a", 1.0)],  # nothing of s9 among the candidates: left out
    }
    q = same_scene_quality(rankings, scene_of_task, scene_of_traj, k=1)
    assert q == {"top1_same_scene": pytest.approx(1 / 3), "recall_at_1": pytest.approx(2 / 3), "n_queries": 3}


def test_calibrated_threshold_abstains_exactly_where_references_hurt():
    """Stage 1's confidence ranks the references; the threshold drops the harmful low ones."""
    from mart_dist.images import encode_png
    from mart_dist.records import Step, Trajectory

    def traj(i):
        img = encode_png(np.full((56, 56, 3), i, np.uint8))
        return Trajectory(f"r{i}", f"t{i}", "train", f"s{i}", "go", "bot", [Step(0, "", "", "{}", img)])

    memory = [traj(i) for i in range(6)]
    # stage 1's score of each candidate: the query's own index / 10 for every candidate
    scores_of = lambda image, trajs: np.array([image[0, 0, 0] / 10 + (0.01 if t.traj_id == "r0" else 0) for t in trajs])  # noqa: E731
    sr = [{"task_id": f"t{i}", "reference_id": None, "sr": 0.5} for i in range(6)]
    top = {i: ("r0" if i else "r1") for i in range(6)}  # r0 wins everywhere except for t0 itself
    gains = {0: -0.5, 1: -0.5, 2: -0.25, 3: 0.25, 4: 0.5, 5: 0.5}
    sr += [{"task_id": f"t{i}", "reference_id": top[i], "sr": 0.5 + g} for i, g in gains.items()]
    out = calibrate_threshold(scores_of, memory, sr)
    assert out["n_tasks"] == 6 and out["abstain_rate"] == pytest.approx(0.5)
    assert 0.2 < out["threshold"] < 0.3  # between the confidences of t2 and t3
    assert out["gain"] == pytest.approx((0.25 + 0.5 + 0.5) / 6)
    never = calibrate_threshold(scores_of, memory, [r if r["reference_id"] is None else {**r, "sr": 1.0} for r in sr])
    assert never["threshold"] == float("-inf") and never["abstain_rate"] == 0.0


def _encoder_memory(small_memory_images):
    from mart_dist import schemas
    from mart_dist.records import Trajectory

    return schemas.read_records("memory", Path(small_memory_images) / "memory" / "test.parquet", Trajectory)


@pytest.mark.slow
def test_two_stage_ranking_is_stage1_order_when_the_reranker_is_off(small_memory_images):
    """Rerank with k = 0 (the re-ranker off) keeps stage 1's order; with k > 0 only the top k
    are re-ordered, by the re-ranker, and the rest keep stage 1's order below them."""
    from mart_dist.images import decode_png
    from mart_dist.retrieval.retrievers import Query, Rerank

    memory = _encoder_memory(small_memory_images)
    stage1 = SceneEncoderRetriever(SceneEmbedder(ViewEncoder(), "all"))

    class Reverse:  # a re-ranker that reverses whatever it is given
        name = "reverse"

        def rank(self, query, trajs):
            return [(t.traj_id, float(n)) for n, t in enumerate(trajs)][::-1]

    task = next(iter({t.task_id: t for t in memory}.values()))
    query = Query(_task_of(task), "", decode_png(task.steps[0].image))
    first = stage1.rank(query, memory)
    off = Rerank("MART", stage1, Reverse(), 0).rank(query, memory)
    assert [i for i, _ in off] == [i for i, _ in first]
    on = Rerank("MART", stage1, Reverse(), 3).rank(query, memory)
    assert [i for i, _ in on[:3]] == [i for i, _ in first[:3]][::-1]
    assert [i for i, _ in on[3:]] == [i for i, _ in first[3:]]


def test_memoised_stage1_scores_equal_a_fresh_embedders_and_follow_the_query_and_the_set(small_memory_images):
    """The embedder keeps the last query's views and their score per trajectory, and
    RankingMemo the rankings of one query by set: every call still equals a fresh embedder's, for
    a new o_1 (same task), for another set, and for a set of other trajectory objects; a ranking
    handed out cannot change the memo."""
    from dataclasses import replace

    from mart_dist.images import decode_png
    from mart_dist.retrieval.retrievers import Query, RankingMemo

    memory = _encoder_memory(small_memory_images)
    model = ViewEncoder().eval()
    kept = SceneEmbedder(model, "all")
    task = _task_of(memory[0])
    images = [decode_png(t.steps[0].image) for t in memory[:2]]
    copies = [replace(t, steps=[replace(t.steps[0], image=memory[-1].steps[0].image), *t.steps[1:]]) for t in memory]
    for image in [images[0], images[1], images[0]]:
        for cands in [memory, memory[1:], memory, copies]:
            fresh = SceneEmbedder(model, "all").scores(image, cands)
            assert np.array_equal(kept.scores(image, cands), fresh)
    calls = []

    class Counting(SceneEncoderRetriever):
        def rank(self, query, trajs):
            calls.append(len(trajs))
            return super().rank(query, trajs)

    memo = RankingMemo(Counting(kept))
    first, other = Query(task, "", images[0]), Query(task, "", images[1])
    a = memo.rank(first, memory)
    a.clear()
    assert memo.rank(first, memory) == SceneEncoderRetriever(SceneEmbedder(model, "all")).rank(first, memory)
    memo.rank(first, memory[1:])
    memo.rank(other, memory)
    memo.rank(first, memory)
    assert calls == [len(memory), len(memory) - 1, len(memory), len(memory)]


def _task_of(traj):
    from mart_dist.records import Task

    return Task(traj.task_id, traj.split, "babyai", traj.scene_id, traj.instruction, [traj.instruction], "goto", [], "{}")


@pytest.mark.slow
def test_stage1_plan_takes_the_encoders_top_and_random_others(small_memory_images):
    from mart_dist.retrieval.retrievers import ranked
    from mart_dist.rollout.plan import stage1_references

    memory = _encoder_memory(small_memory_images)
    cfg = PlanConfig(references_per_task=5, random_references=2, strategy="stage1", seed=0)
    score = {t.traj_id: float(n) for n, t in enumerate(memory)}  # a fixed score: the last trajectories first
    rank = lambda task, trajs: ranked([t.traj_id for t in trajs], [score[t.traj_id] for t in trajs])  # noqa: E731
    kept_own = 0
    for traj in memory:
        refs = stage1_references(_task_of(traj), memory, cfg, rank)
        assert len(refs) == len(set(refs)) == 5
        pool = [t for t in memory if t.traj_id in refs or t.task_id != traj.task_id]
        own = traj.traj_id in refs
        kept_own += own
        ranked_pool = sorted((t for t in memory if own or t.task_id != traj.task_id), key=lambda t: -score[t.traj_id])
        assert {t.traj_id for t in ranked_pool[:3]} <= set(refs)  # the top K - random
        assert pool
    assert 0 < kept_own < len(memory)  # the own trajectory is a candidate for some tasks, not all


def test_distractors_are_candidates_only_and_a_copy_of_the_query_in_another_home_takes_its_top1(small_memory_images):
    """memory_quality with distractors: a distractor never is a query (their count is the memory's),
    and a distractor that is the query's own trajectory under another home's name outscores every
    sibling (its start panorama is the query), so top-1 same home falls to the share of ties."""
    from dataclasses import replace

    from mart_dist import schemas
    from mart_dist.records import Trajectory
    from mart_dist.train.scene_encoder import memory_quality

    memory = schemas.read_records("memory", small_memory_images / "memory" / "train.parquet", Trajectory)
    embedder = SceneEmbedder(ViewEncoder().eval(), "all")
    plain = memory_quality(embedder, memory)
    copies = [replace(t, traj_id=f"copy/{t.traj_id}", scene_id=f"elsewhere/{t.scene_id}") for t in memory]
    crowded = memory_quality(embedder, memory, distractors=copies)
    assert crowded["n_queries"] == plain["n_queries"] == len(memory)
    # only a sibling with the very same start panorama (a tie) can keep a query's top-1
    tied = [any(o is not t and o.scene_id == t.scene_id and o.steps[0].image == t.steps[0].image for o in memory) for t in memory]
    assert crowded["top1_same_scene"] <= np.mean(tied) < plain["top1_same_scene"]
    assert crowded["recall_at_8"] <= plain["recall_at_8"]


def _random_samples(rng, prefix: str, homes: int, per_home: int) -> list:
    """Samples of random pixels: 4 query views and 6 reference views each, homes ``<prefix>home<h>``."""
    from mart_dist.train.scene_encoder import Sample

    views = lambda n: rng.integers(0, 255, (n, 56, 56, 3), dtype=np.uint8)  # noqa: E731
    return [
        Sample(f"{prefix}home{h}", "go to the red ball", [], views(4), views(6), "")
        for h in range(homes)
        for _ in range(per_home)
    ]


def test_mined_negatives_are_other_homes_ranked_by_the_encoder():
    """ANCE mining: a sample's mined negatives are never of its own home, come best first by the
    current encoder's late interaction, and the encoder's train/eval mode is left as it was."""
    from mart_dist.train.scene_encoder import mine_negatives

    rng = np.random.default_rng(0)
    pool = _random_samples(rng, "", homes=5, per_home=3)
    model = ViewEncoder().train()
    mined = mine_negatives(model, pool, keep=6, views=0, rng=rng)
    assert model.training and set(mined) == {id(s) for s in pool}
    model.eval()
    with torch.no_grad():
        for s in pool[:4]:
            negs = mined[id(s)]
            assert negs and all(n.scene_id != s.scene_id for n in negs)
            q = model(torch.from_numpy(s.query))[None]

            def score(n, q=q):
                r = model(torch.from_numpy(n.views))[None]
                return late_interaction(q, torch.ones(1, 4, dtype=torch.bool), r, torch.ones(1, 6, dtype=torch.bool)).item()

            scores = [score(n) for n in negs]
            assert scores == sorted(scores, reverse=True)
            others = [n for n in pool if n.scene_id != s.scene_id and all(n is not x for x in negs)]
            best_other = max(score(n) for n in others)
            assert best_other <= scores[-1] + 1e-5


def test_a_room_positive_shows_the_start_room_and_a_target_before_anything_less_and_home_takes_any():
    """``room``: a sibling that entered o_1's room and saw a target beats one that only entered the
    room, which beats one that only saw a target; ``home`` draws from every sibling."""
    from mart_dist.train.scene_encoder import Sample, _positive

    empty = np.zeros((1, 1, 1, 3), dtype=np.uint8)
    sib = lambda rooms, feedback: Sample("h", "go to the red ball", [], empty, empty, feedback, (0, 0), frozenset(rooms))  # noqa: E731
    q = sib([(0, 0)], "")
    q.targets.append("red ball")
    both, room, seen, none = (
        sib([(0, 0)], "you see red ball 1"),
        sib([(0, 0)], ""),
        sib([(1, 0)], "you see red ball 1"),
        sib([(1, 0)], ""),
    )
    rng = np.random.default_rng(0)
    for pool, want in [([none, seen, room, both], both), ([none, seen, room], room), ([none, seen], seen), ([none], none)]:
        assert all(_positive(q, pool, rng) is want for _ in range(5))
    drawn = {id(_positive(q, [none, seen, room, both], rng, "home")) for _ in range(60)}
    assert drawn == {id(none), id(seen), id(room), id(both)}
    with pytest.raises(ValueError, match="one trajectory"):
        _positive(q, [], rng)


@pytest.mark.slow
def test_pretraining_streams_homes_caches_by_config_and_learns(ray_local, tmp_path, small_memory_images):
    """A short pretraining: it writes weights, curves and history under the config's hash; a second
    call with the same config trains nothing; the loss falls below chance's."""
    from mart_dist import schemas
    from mart_dist.jobs.scene_encoder import CURVES_FILE, cached_encoder, encoder_dir, pretrain_scene_encoder
    from mart_dist.records import Trajectory

    benchmark = schemas.read_records("memory", small_memory_images / "memory" / "train.parquet", Trajectory)

    cfg = SceneEncoderConfig(
        cache_dir=tmp_path / "cache",
        benchmark=BenchmarkConfig(train_scenes=6, test_scenes=1, tasks_per_scene=3),
        steps=24,
        batch_scenes=6,
        hard_negatives=2,
        window_chunks=3,
        steps_per_chunk=8,
        eval_every=12,
        eval_scenes=6,
        eval_memory_dir=small_memory_images,
        eval_distractors=[8],
        final_distractors=[12],
        mined_negatives=4,
        mine_every=6,
        mlflow={"enabled": True},
    )
    assert cached_encoder(cfg) is None
    path = pretrain_scene_encoder(cfg)
    assert path == encoder_dir(cfg) and path.name == config_hash(cfg.identity())
    meta = json.loads((path / META_FILE).read_text())
    assert meta["config_hash"] == path.name and (path / CURVES_FILE).exists()
    steps = [h["step"] for h in meta["history"]]
    assert steps == [0, 12, 24]
    assert all("heldout.top1_same_scene" in h and "benchmark.recall_at_8" in h for h in meta["history"])
    assert all(0 <= h["benchmark:8.top1_same_scene"] <= 1 for h in meta["history"])  # beside 8 distractor trajectories
    assert ["benchmark:12.recall_at_8" in h for h in meta["history"]] == [False, False, True]  # the last point only
    chunks = sorted((tmp_path / "cache" / "distractors").glob("*/chunk-*/memory.parquet"))  # a cache entry per chunk
    others = [t for chunk in chunks for t in schemas.read_records("memory", chunk, Trajectory)]
    assert len(others) >= 8 and all(t.scene_id.startswith("distractor") for t in others)
    assert not {t.scene_id for t in others} & {t.scene_id for t in benchmark}
    assert meta["history"][-1]["homes_seen"] == 6 * (2 + 24 // 8)  # 2 chunks to start, then one every 8 steps
    assert meta["history"][-1]["loss"] < math.log(6 + 2)  # below a uniform guess over the batch's references
    mtime = (path / META_FILE).stat().st_mtime
    assert pretrain_scene_encoder(cfg.model_copy(update={"eval_memory_dir": None})) == path  # same identity: cached
    assert (path / META_FILE).stat().st_mtime == mtime
    assert cached_encoder(cfg.model_copy(update={"seed": 1})) is None  # another seed is another encoder


def test_shipped_encoders_match_their_config_hash_and_the_default_pipeline_uses_one():
    """Every encoder shipped in the package is named by the hash of the config it holds (so
    `mart pretrain-scene-encoder` with that config reproduces it), and the default pipeline's
    encoder is among them (a fresh clone's pipeline starts warm)."""
    from mart_dist.config import load_config
    from mart_dist.jobs.pipeline import PipelineConfig, stage_configs
    from mart_dist.jobs.scene_encoder import SHIPPED

    shipped = sorted(p for p in SHIPPED.iterdir() if (p / META_FILE).exists())
    assert shipped
    for path in shipped:
        meta = json.loads((path / META_FILE).read_text())
        assert path.name == meta["config_hash"] == config_hash(meta["config"])
        assert SceneEncoderConfig.model_validate(meta["config"]).identity() == meta["config"]
    root = Path(__file__).resolve().parent.parent / "jobs"
    for name in ("pipeline.yaml", "pipeline_grey.yaml", "pipeline_smoke.yaml"):
        encoder = stage_configs(load_config(root / name, PipelineConfig))["encoder"]
        assert config_hash(encoder.identity()) in {p.name for p in shipped}, name


def test_the_pretraining_command_exports_the_shipped_encoder(tmp_path):
    """`mart pretrain-scene-encoder` on its shipped config, with an empty cache: the shipped encoder
    is exported (nothing trained), and the log and the MLflow run land beside the export."""
    import mlflow

    from mart_dist.cli import main

    config = Path(__file__).resolve().parent.parent / "jobs" / "pretrain_scene_encoder.yaml"
    run = tmp_path / "run"
    argv = ["pretrain-scene-encoder", "--config", str(config), f"cache_dir={tmp_path / 'cache'}"]
    assert main([*argv, f"export_dir={run / 'scene_encoder'}"]) == 0
    assert (run / "scene_encoder" / "scene_encoder.safetensors").exists()
    assert (run / "logs" / "pretrain-scene-encoder.log").exists()
    client = mlflow.MlflowClient(f"sqlite:///{run / 'mlflow.db'}")
    (r,) = client.search_runs([client.get_experiment_by_name("mart-dist").experiment_id])
    assert r.data.tags["mart.scene_encoder"].endswith("(shipped with the package, copied into the cache)")  # nothing trained


def test_local_descriptors_give_each_view_regions_squared_vectors_wherever_views_are_embedded(small_memory_images, tmp_path):
    """regions 2: a view becomes 4 unit vectors, a view's together, in the query, the memory's sets,
    the index job's task and the scorer's eye; a saved encoder keeps its regions."""
    from mart_dist import schemas
    from mart_dist.jobs.index_memory import embed_centroids
    from mart_dist.records import Trajectory
    from mart_dist.retrieval.eye import SceneEye
    from mart_dist.retrieval.stage1.encoder import EncoderShape, load_stage1, save_encoder, trajectory_views

    torch.manual_seed(0)
    model = ViewEncoder(EncoderShape(regions=2)).eval()
    save_encoder(model, tmp_path / "enc", {"images": "all", "seed": 0, "tau": 0.05}, [])
    embedder = load_stage1(tmp_path / "enc")
    assert embedder.model.per_view == 4
    memory = schemas.read_records("memory", small_memory_images / "memory" / "train.parquet", Trajectory)[:3]
    sets = embedder.memory(memory)
    for t, s in zip(memory, sets):
        n_views = len(trajectory_views(t, "all", 56))
        assert s.shape == (4 * n_views, 64) and torch.allclose(s.norm(dim=1), torch.ones(len(s)), atol=1e-5)
    from mart_dist.images import decode_png

    panorama = decode_png(memory[0].steps[0].image)
    q = embedder.query(panorama)
    assert q.shape == (4 * len(split_views(panorama, 56)), 64)
    assert torch.allclose(q, sets[0][: len(q)], atol=1e-5)  # the start panorama's views come first in its set
    import pyarrow as pa

    from mart_dist.records import to_row

    out = embed_centroids(pa.Table.from_pylist([to_row(t) for t in memory]), str(tmp_path / "enc"), "all", "r2", 4, 1)
    assert out["centroids"].shape == (3, 4 * 64)
    eye = SceneEye(tmp_path / "enc", hidden=8)
    assert eye.tokens(panorama) == len(q) and eye([panorama])[0].shape == (len(q), 8)


@pytest.mark.slow
def test_the_view_store_streams_the_scores_the_embedder_gives_and_float16_keeps_the_ranking(small_memory_images, tmp_path):
    """Stage 1's exact scores over a view store on disk (chunks of 2 trajectories) equal the
    in-memory embedder's within float32 rounding, and a home's score is the late interaction with
    its trajectories' views together; float16 storage moves no score by 2e-3;
    a rerun keeps the chunks it finds, and a store that is not there is a named error."""
    from mart_dist.errors import InputError
    from mart_dist.images import decode_png
    from mart_dist.retrieval.stage1 import view_store
    from mart_dist.retrieval.stage1.encoder import set_scores

    memory = _encoder_memory(small_memory_images)
    embedder = SceneEmbedder(ViewEncoder().eval(), "all")
    views = [embedder.query(decode_png(t.steps[0].image)) for t in memory]
    batches = [memory[i : i + 2] for i in range(0, len(memory), 2)]
    full = view_store.build_store(embedder, batches, tmp_path / "f32", "h", "float32")
    own = [t.traj_id for t in memory]
    scored = view_store.all_scores(full, views, own)
    ids, scores = scored.ids, scored.trajectories
    assert ids == own and scored.scenes == [t.scene_id for t in memory]
    for q, image_views in enumerate(views):
        assert np.allclose(scores[q], embedder.view_scores(image_views, memory), atol=1e-5)
        for h, home in enumerate(scored.homes):
            union = [embedder.memory([t])[0] for t in memory if t.scene_id == home and t.traj_id != own[q]]
            if union:  # a home: the late interaction with its trajectories' views together, the query's own left out
                assert scored.home_scores[q, h] == pytest.approx(set_scores(image_views, [torch.cat(union)])[0], abs=1e-5)
        first = view_store.home_first(scored, q, 3, {own[q]})
        top_home = scored.homes[int(np.argmax(scored.home_scores[q]))]
        assert first and all(i != own[q] for i in first) and dict(zip(ids, scored.scenes))[first[0]] == top_home
    half = view_store.build_store(embedder, batches, tmp_path / "f16", "h", "float16")
    approx = view_store.all_scores(half, views).trajectories
    assert np.abs(approx - scores).max() < 2e-3  # float16's rounding of unit vectors (whether ranks hold: the bench)
    for q, t in enumerate(memory):
        assert t.traj_id not in view_store.top_k(ids, scores[q], len(ids), {t.traj_id})
    among = set(ids[:3])
    assert set(view_store.top_k(ids, scores[0], 8, among=among)) <= among
    mtime = (full / "chunk-00000.npy").stat().st_mtime
    view_store.build_store(embedder, batches, full, "h", "float32")
    assert (full / "chunk-00000.npy").stat().st_mtime == mtime
    with pytest.raises(InputError, match="no view store here"):
        list(view_store.chunks(tmp_path / "none"))


def test_mining_reaches_the_bank_beyond_the_window():
    """With a bank, the window's samples are queries and every home of the last ``bank`` chunks a
    candidate negative: a home that has left the window is still mined, one older is not."""
    from mart_dist.train.scene_encoder import Window, mine_negatives

    rng = np.random.default_rng(1)
    window = Window(1, bank=3)
    for c in range(4):
        window.add(_random_samples(rng, f"chunk{c}/", homes=2, per_home=2))
    assert {s.scene_id.split("/")[0] for s in window.samples()} == {"chunk3"}
    assert {s.scene_id.split("/")[0] for s in window.bank_samples()} == {"chunk1", "chunk2", "chunk3"}
    mined = mine_negatives(ViewEncoder(), window.samples(), keep=12, views=0, rng=rng, bank=window.bank_samples())
    for s in window.samples():
        negs = mined[id(s)]
        assert all(n.scene_id != s.scene_id for n in negs)
        assert {n.scene_id.split("/")[0] for n in negs} == {"chunk1", "chunk2", "chunk3"}  # 10 others, all kept
    assert Window(2).bank.maxlen == 2  # no bank: the window's own chunks
