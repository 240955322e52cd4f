"""Retrievers, the cached scoring path, the paper's metrics and the evaluation job (Ray local mode)."""

import json

import numpy as np
import pytest
from conftest import episode_record, untrained_scene_encoder

from mart_dist import schemas
from mart_dist.config import EvaluateConfig, LocalModelConfig, ScorerModelConfig
from mart_dist.images import image_key
from mart_dist.jobs.evaluate import evaluate
from mart_dist.metrics import episode_metrics, summarise
from mart_dist.records import Step, Task, Trajectory
from mart_dist.retrieval.local_model import build_local_model
from mart_dist.retrieval.prompting import PLAIN_QUESTION, Prompt
from mart_dist.retrieval.retrievers import (
    ColourHistogram,
    MartRetriever,
    OracleRetriever,
    PlainRetriever,
    Query,
    Rerank,
    SimilarityRetriever,
    ranked,
)
from mart_dist.retrieval.scorer import build_scorer, save_scorer
from mart_dist.retrieval.scoring import naive_scores

TINY = {"hidden": 32, "intermediate": 64, "layers": 1}
TEXT = "task go to the red ball now <image> red_ball_1 ref go to the blue key m <image> start do MoveAhead x3 score"


def _scorer_dir(tmp, backbone="llava", use_images=True):
    cfg = ScorerModelConfig(backbone=backbone, use_images=use_images, local=TINY, lora={"dropout": 0.0})
    base = build_local_model(
        tmp / "base", [TEXT, PLAIN_QUESTION, "go to the grey box , pick up the green key"], cfg.local, backbone
    )
    scorer, processor = build_scorer(str(base), cfg)
    return save_scorer(scorer, processor, tmp / "scorer", str(base), cfg), base, cfg


@pytest.mark.parametrize("backbone", ["llava", "llava_next"])
@pytest.mark.parametrize("prefix_cache", [True, False])
def test_cached_batched_scores_equal_naive(tmp_path, backbone, prefix_cache):
    scorer_dir, _, _ = _scorer_dir(tmp_path, backbone)
    mart = MartRetriever(scorer_dir, batch_size=3, prefix_cache=prefix_cache)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (40, 40, 3), dtype=np.uint8) for _ in range(4)]
    prompts = [Prompt(TEXT.replace("blue key", "blue key " * (i % 3 + 1)), [imgs[0], imgs[1 + i % 3]]) for i in range(7)]
    prompts.append(Prompt("task go to the red ball now <image> red_ball_1 score", [imgs[0]]))  # ends inside the prefix
    engine = mart.engine
    fast = engine.scores(prompts)
    slow = naive_scores(engine.backbone, engine.head, engine.processor, prompts, 1024)
    np.testing.assert_allclose(fast, slow, atol=1e-4)
    assert engine.stats["images_embedded"] == 4  # each distinct image once
    engine.scores(prompts)
    assert engine.stats["images_embedded"] == 4  # and never again
    assert (engine.stats["prefix_tokens"] > 0) == prefix_cache
    assert len(set(np.round(fast, 6))) > 1  # the candidates really differ


@pytest.mark.parametrize("backbone", ["llava", "llava_next"])
def test_prefix_cache_stops_at_the_first_image_that_differs(tmp_path, backbone):
    """Candidates with identical text that differ only in a milestone image: every image
    placeholder has the same token id, so a token-level prefix would run through the image
    and give all of them candidate 0's features."""
    scorer_dir, _, _ = _scorer_dir(tmp_path, backbone)
    engine = MartRetriever(scorer_dir, batch_size=2, prefix_cache=True).engine
    rng = np.random.default_rng(1)
    o1, *milestone = [rng.integers(0, 255, (40, 40, 3), dtype=np.uint8) for _ in range(4)]
    prompts = [Prompt(TEXT, [o1, m]) for m in milestone]  # the same text three times
    fast = engine.scores(prompts)
    slow = naive_scores(engine.backbone, engine.head, engine.processor, prompts, 1024)
    np.testing.assert_allclose(fast, slow, atol=1e-4)
    assert len(set(np.round(slow, 6))) == 3  # the images do change the score
    assert engine.stats["prefix_tokens"] > 0  # the shared o_1 part is still cached


def _traj(traj_id, scene, instruction, image=None):
    meta = json.dumps({"agent": {"x": 1, "y": 1, "dir": 0}, "visible": [], "subtasks_done": [False]})
    steps = [Step(0, "You see a red ball 1.", "MoveAhead", meta, image), Step(1, "You see a red ball 1.", "", meta, None)]
    return Trajectory(traj_id, traj_id, "test", scene, instruction, "babyai_bot", steps)


def _task(task_id="t0", scene="s0", instruction="go to the red ball"):
    return Task(task_id, "test", "babyai", scene, instruction, [instruction], "goto", ["red ball"], "{}")


def test_image_keys_follow_content_and_read_only_keys_are_kept():
    img = np.zeros((4, 4, 3), np.uint8)
    before = image_key(img)
    img[0, 0, 0] = 1
    assert image_key(img) != before  # a writeable array is hashed on every call
    frozen = img.copy()
    frozen.setflags(write=False)
    assert image_key(frozen) == image_key(img)  # the same content, the same key
    assert image_key(frozen) is image_key(frozen)  # and a read-only array's key is kept


def test_memoised_reference_parts_render_the_uncached_prompt(tmp_path):
    """The reference part is rendered once per (task, reference); each query's own o_1 and
    feedback must still reach its prompts."""
    from mart_dist.abstraction import MilestoneAbstractor
    from mart_dist.images import encode_png
    from mart_dist.retrieval.data import reference_prompt

    scorer_dir, _, _ = _scorer_dir(tmp_path)
    mart = MartRetriever(scorer_dir)
    rng = np.random.default_rng(2)
    memory = [_traj(f"m{i}", "s0", "go to the red ball", encode_png(rng.integers(0, 255, (8, 8, 3), np.uint8))) for i in range(3)]
    task = _task()
    for feedback in ("You see a red ball 1.", "You see a grey key 1."):
        o1 = rng.integers(0, 255, (8, 8, 3), np.uint8)
        got = mart.prompts(Query(task, feedback, o1), memory)
        want = [reference_prompt(mart.template, task, feedback, o1, t, MilestoneAbstractor(), mart.cfg) for t in memory]
        assert [p.text for p in got] == [p.text for p in want]
        assert all(len(a.images) == len(b.images) == 2 for a, b in zip(got, want))
        assert all(np.array_equal(x, y) for a, b in zip(got, want) for x, y in zip(a.images, b.images))
        assert all(a.images[0] is o1 for a in got)
    other = [_traj(t.traj_id, "s0", "open the grey door", t.steps[0].image) for t in memory]  # same ids, other content
    assert all("open the grey door" in p.text for p in mart.prompts(Query(task, "You see a red ball 1.", o1), other))


def test_rap_ranks_same_text_first_and_breaks_ties_by_image():
    from mart_dist.images import encode_png

    red = np.zeros((8, 8, 3), np.uint8)
    red[..., 0] = 200
    blue = np.zeros((8, 8, 3), np.uint8)
    blue[..., 2] = 200
    memory = [
        _traj("a-other-scene", "s1", "go to the red ball", encode_png(blue)),
        _traj("b-same-scene", "s0", "go to the red ball", encode_png(red)),
        _traj("c-other-task", "s0", "open the grey door", encode_png(red)),
    ]
    query = Query(_task(), "You see a red ball 1.", red)
    text_only = SimilarityRetriever(1.0, 0.0).rank(query, memory)
    assert {i for i, _ in text_only[:2]} == {"a-other-scene", "b-same-scene"} and text_only[2][0] == "c-other-task"
    both = SimilarityRetriever(0.5, 0.5).rank(query, memory)
    assert both[0][0] == "b-same-scene"  # the image decides the text tie
    assert dict(both)["a-other-scene"] < dict(both)["b-same-scene"] - 0.2
    hist = ColourHistogram()([red, blue])
    assert np.allclose(np.linalg.norm(hist, axis=1), 1.0) and hist[0] @ hist[1] < 0.5


def test_mart_lp_rerank_and_oracle_rankings(tmp_path):
    scorer_dir, base, cfg = _scorer_dir(tmp_path, use_images=False)
    memory = [
        _traj(f"m{i}", f"s{i % 2}", ["go to the red ball", "open the grey door", "go to the blue key"][i % 3]) for i in range(6)
    ]
    query = Query(_task(), "You see a red ball 1.", None)
    mart = MartRetriever(scorer_dir).rank(query, memory)
    assert sorted(i for i, _ in mart) == sorted(t.traj_id for t in memory)
    assert [s for _, s in mart] == sorted((s for _, s in mart), reverse=True)
    lp = PlainRetriever(str(base), cfg).rank(query, memory)
    assert all(0.0 < s < 1.0 for _, s in lp)  # p(Yes) / (p(Yes) + p(No))
    sim = SimilarityRetriever(1.0, 0.0)
    sl = Rerank("SL", sim, PlainRetriever(str(base), cfg), k=3).rank(query, memory)
    top3 = {i for i, _ in sim.rank(query, memory)[:3]}
    assert {i for i, _ in sl[:3]} == top3
    assert [i for i, _ in sl[3:]] == [i for i, _ in sim.rank(query, memory)[3:]]
    assert [s for _, s in sl] == sorted((s for _, s in sl), reverse=True)
    sr = [{"task_id": "t0", "reference_id": r, "sr": v} for r, v in (("m1", 0.5), ("m4", 1.0), ("m2", 1.0), ("m3", None))]
    assert OracleRetriever(sr).rank(query, memory) == [("m2", 1.0), ("m4", 1.0), ("m1", 0.5)]
    fewer_steps = OracleRetriever(sr, {("t0", "m4"): 12.0, ("t0", "m2"): 30.0}).rank(query, memory)
    assert [i for i, _ in fewer_steps] == ["m4", "m2", "m1"]  # an SR tie goes to the faster reference
    assert ranked(["b", "a"], [1.0, 1.0]) == [("a", 1.0), ("b", 1.0)]


def test_lp_needs_yes_and_no_tokens(tmp_path):
    cfg = ScorerModelConfig(local=TINY)
    base = build_local_model(tmp_path / "base", [TEXT], cfg.local)
    with pytest.raises(ValueError, match="no token for 'Yes'"):
        PlainRetriever(str(base), cfg)


def _row(success, subs, steps, sub_steps, status=None, task_id="t"):
    return episode_record(task_id, None, success, status, steps, subs, sub_steps)


def test_metrics_count_failures_at_the_step_limit():
    h = 10
    ok = episode_metrics(_row(True, [True, True], 7, [3, 4]), h)
    assert ok == {"sr": 1.0, "sr_sub": 1.0, "as": 7.0, "as_sub": 3.5}
    failed_second = episode_metrics(_row(False, [True, False], 13, [3, 10]), h)
    assert failed_second == {"sr": 0.0, "sr_sub": 0.5, "as": 20.0, "as_sub": 6.5}
    failed_first = episode_metrics(_row(False, [False, False], 10, [10]), h)  # sub-task 2 never reached
    assert failed_first["as"] == 20.0 and failed_first["as_sub"] == 10.0
    rows = [
        _row(True, [True, True], 7, [3, 4]),
        _row(False, [True, False], 13, [3, 10]),
        _row(False, [False, False], 0, [], status="infra_error"),
    ]
    s = summarise(rows, h)
    assert s["sr"] == 0.5 and s["as"] == 13.5 and s["n_episodes"] == 2 and s["infra_errors"] == 1  # infra excluded
    rows2 = [_row(True, [True], 5, [5], task_id="a"), _row(False, [False], 10, [10], task_id="b")]
    s2 = summarise(rows2 * 2, h)
    assert s2["sr"] == 0.5 and s2["sr_lo"] <= 0.5 <= s2["sr_hi"] and s2["n_tasks"] == 2


def _eval_cfg(memory, scorer_dir, out, **kw):
    return EvaluateConfig.model_validate(
        {
            "memory_dir": str(memory),
            "scorer_dir": str(scorer_dir),
            "output_dir": str(out),
            "repeats": 2,
            "max_tasks": 3,
            "top_k": 3,
            "rap": {"image_weight": 0.0},
            "probe": {"references_per_task": 3, "repeats": 1, "seed": 1, "strategy": "coverage"},
            "ray": {"num_actors": 2, "actor_num_cpus": 0.5},
            "mlflow": {"enabled": False},
            **kw,
        }
    )


def _untrained_scorer(small_memory, tmp_path, template="compact"):
    from mart_dist.retrieval.local_model import build_local_model as build

    cfg_m = ScorerModelConfig(
        use_images=False, local=LocalModelConfig(**TINY), lora={"dropout": 0.0}, template=template, max_length=4096
    )
    texts = [t.instruction for t in schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)]
    base = build(tmp_path / "base", [*texts, TEXT, PLAIN_QUESTION, "you see a red ball 1 . the door is open"], cfg_m.local)
    scorer, processor = build_scorer(str(base), cfg_m)
    return save_scorer(scorer, processor, tmp_path / "scorer", str(base), cfg_m)


def test_evaluation_runs_every_method_and_resumes(small_memory_images, tmp_path, ray_local):
    small_memory = small_memory_images  # stage 1 reads the memory's images
    scorer_dir = _untrained_scorer(small_memory, tmp_path)
    out = tmp_path / "eval"
    cfg = _eval_cfg(small_memory, scorer_dir, out, scene_encoder=str(untrained_scene_encoder(tmp_path / "encoder")))
    assert {"Scene encoder", "Scene encoder + RAP", "MART", "MART one-stage", "MART+Abstain"} <= set(cfg.methods)  # every method
    first = evaluate(cfg)
    assert set(first) == {"with_own", "novel_task"}
    for protocol, by_method in first.items():
        assert set(by_method) == set(cfg.methods)
        for m, r in by_method.items():
            assert r["n_tasks"] == 3 and r["n_episodes"] == 6 and 0.0 <= r["sr"] <= 1.0, (protocol, m)
            assert r["as"] <= 3 * cfg.episode.horizon_per_subtask
    rows = schemas.read_table("retrievals", out / "retrievals.parquet").to_pylist()
    top1 = {(r["protocol"], r["method"], r["task_id"], r["repeat"]): r["reference_id"] for r in rows if r["rank"] == 0}
    memory = schemas.read_records("memory", small_memory / "memory" / "test.parquet", Trajectory)
    own = {t.task_id: t.traj_id for t in memory}
    novel = [r for r in rows if r["protocol"] == "novel_task"]
    assert novel and all(r["reference_id"] != own[r["task_id"]] for r in novel)  # the own trajectory is no candidate
    assert any(r["reference_id"] == own[r["task_id"]] for r in rows if r["protocol"] == "with_own")
    stage1_top = {}  # Scene encoder + RAP re-orders MART's candidate set: stage 1's top rerank_k
    for r in rows:
        if r["method"] == "Scene encoder" and r["rank"] < cfg.rerank_k:
            stage1_top.setdefault((r["protocol"], r["task_id"], r["repeat"]), set()).add(r["reference_id"])
    similar = [(k, ref) for k, ref in top1.items() if k[1] == "Scene encoder + RAP"]
    assert similar and all(ref in stage1_top[(p, t, rep)] for (p, _, t, rep), ref in similar)
    probe_sr = schemas.read_table("sr", out / "probe" / "sr.parquet").to_pylist()
    probed = {(r["task_id"], r["reference_id"]): r["sr"] for r in probe_sr if r["reference_id"]}
    for (protocol, method, t, _), ref in top1.items():  # each protocol's Oracle took its best-measured candidate
        if method == "Oracle":
            allowed = [s for (tt, i), s in probed.items() if tt == t and (protocol == "with_own" or i != own[t])]
            assert probed[(t, ref)] == max(allowed)
    assert all((t, own[t]) in probed for t in own if t in {k[2] for k in top1})  # the coverage probe has the own one
    saved = json.loads((out / "results.json").read_text())
    assert (
        saved["novel_task"]["MART"]["n_episodes"] == 6 and saved["with_own"]["MART"]["sr_lo"] <= saved["with_own"]["MART"]["sr"]
    )
    diff = saved["differences"]["novel_task"]["MART-PA"]
    assert diff["lo"] <= diff["diff"] <= diff["hi"] and set(saved["differences"]["with_own"]) == {
        "MART-RAP",
        "MART-PA",
        "MART-Scene encoder",
        "MART-Scene encoder + RAP",
        "MART-Oracle",
    }
    assert set(saved["retrieval"]["novel_task"]) == {m for m in cfg.methods if m not in ("PA", "Oracle", "MART w/o Abstraction")}
    assert (out / "figure2.png").exists() and (out / "sr_by_method.png").exists()
    md = (out / "results.md").read_text()
    assert md.count("| SR ↑ |") == 2 and "memory protocol: novel_task" in md and "LP (untrained base)" in md
    # half-finished: drop half the rollouts, rerun -> only those run again, same results
    episodes = schemas.read_table("episodes", out / "rollouts" / "episodes").to_pylist()
    for p in (out / "rollouts" / "episodes").glob("*.parquet"):
        p.unlink()
    schemas.write_table("episodes", episodes[: len(episodes) // 2], out / "rollouts" / "episodes" / "part-0.parquet")
    stamp = (out / "retrievals.parquet").stat().st_mtime_ns
    again = evaluate(cfg)
    assert (out / "retrievals.parquet").stat().st_mtime_ns == stamp  # retrieval reused, not redone
    assert len(schemas.read_table("episodes", out / "rollouts" / "episodes")) == len(episodes)
    assert again == first  # episodes are a function of (task, reference, repeat, seed)


def test_each_repeat_retrieves_from_its_own_first_observation(small_memory, tmp_path, ray_local):
    """Repeats start elsewhere: repeat r's query is PA's repeat-r o_1, and repeat r's episode
    follows repeat r's top-1."""
    from mart_dist.jobs.evaluate import eval_seed
    from mart_dist.retrieval.data import start_observations

    out = tmp_path / "eval"
    scorer = _untrained_scorer(small_memory, tmp_path, template="paper")  # its prompt holds o_1's whole feedback
    cfg = _eval_cfg(small_memory, scorer, out, methods=["PA", "MART one-stage"], protocols=["with_own"])
    evaluate(cfg)
    starts = start_observations(out / "probe", per_repeat=True)
    tasks = sorted({t for t, _ in starts})
    assert {r for _, r in starts} == {0, 1}
    assert any(starts[(t, 0)][0] != starts[(t, 1)][0] for t in tasks)  # the repeats really start elsewhere
    rows = schemas.read_table("retrievals", out / "retrievals.parquet").to_pylist()
    scores = {}
    for r in rows:
        scores.setdefault((r["task_id"], r["repeat"]), {})[r["reference_id"]] = r["score"]
    differ = [t for t in tasks if starts[(t, 0)][0] != starts[(t, 1)][0]]
    assert any(scores[(t, 0)] != scores[(t, 1)] for t in differ)  # scored from each repeat's own o_1
    top1 = {(r["task_id"], r["repeat"]): r["reference_id"] for r in rows if r["rank"] == 0}
    ran = {
        (e["task_id"], e["seed"]): e["reference_id"]
        for e in schemas.read_table("episodes", out / "rollouts" / "episodes").to_pylist()
    }
    for (t, rep), ref in top1.items():
        assert ran[(t, eval_seed(cfg, t, rep))] == ref


def test_retrieval_actors_rank_as_one_process_and_pass_config_errors_on(small_memory, tmp_path, ray_local):
    """Two actors, tasks in any order of completion: the rankings one process gives, in task
    order; a config error inside an actor reaches the caller as itself (exit 2), not a traceback."""
    from mart_dist.errors import InputError
    from mart_dist.retrieval.actors import TaskQueries, protocol_candidates, rank_all
    from mart_dist.retrieval.factory import build_retrievers

    cfg = _eval_cfg(small_memory, _untrained_scorer(small_memory, tmp_path), tmp_path / "eval", max_tasks=None)
    memory = schemas.read_records("memory", small_memory / "memory" / "test.parquet", Trajectory)
    tasks = schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)
    items = [TaskQueries(t, [Query(t, f"You see a red ball {r}.", None) for r in range(2)] + [None]) for t in tasks]
    methods = ["LP", "MART one-stage", "RAP", "SL"]
    got = rank_all(cfg, methods, [], {}, memory, items)
    local = build_retrievers(cfg, methods, [], {})
    for protocol in cfg.protocols:
        for m in methods:
            assert list(got[protocol][m]) == [(t.task_id, r) for t in tasks for r in range(3)]  # task order
            for item in items:
                for r, query in enumerate(item.queries):
                    mine = got[protocol][m][(item.task.task_id, r)]
                    if query is None:
                        assert mine == []  # no o_1: nothing to rank
                        continue
                    want = local[m].rank(query, protocol_candidates(protocol, item.task, memory))
                    assert [i for i, _ in mine] == [i for i, _ in want]
                    np.testing.assert_allclose([s for _, s in mine], [s for _, s in want], atol=1e-5)
    with_images = cfg.model_copy(update={"rap": cfg.rap.model_copy(update={"image_weight": 0.5})})
    with pytest.raises(InputError, match="RAP with image_weight > 0"):  # the memory holds no images
        rank_all(with_images, ["RAP"], [], {}, memory, items[:1])


def test_unknown_method_is_a_config_error(tmp_path):
    from mart_dist.config import ConfigError, load_config

    path = tmp_path / "e.yaml"
    path.write_text("memory_dir: a\nscorer_dir: b\noutput_dir: c\nmethods: [MART, Best]\n")
    with pytest.raises(ConfigError, match="unknown method"):
        load_config(path, EvaluateConfig)


def test_mllm_agent_evaluation_gives_the_ablation_the_full_trajectory(small_memory_images, tmp_path, ray_local):
    """The MLLM agent (FAKE endpoint, tests/fake_openai.py: no LLM) with its judge and the MLLM
    abstraction: MART hands over the model's milestones, MART w/o Abstraction every step."""
    from fake_openai import FakeEndpoint

    def answer(body):
        text = body["messages"][0]["content"][0]["text"]
        if text.startswith("[abstraction]"):
            return 200, "1. Start: <Image 0>. <Feedback 0>. Actions: MoveAhead"
        return 200, "Answer: False" if text.startswith("[success]") else "Reasoning: explore.\nAction: MoveAhead"

    ep = FakeEndpoint(responder=answer)
    try:
        cfg = _eval_cfg(
            small_memory_images,
            _untrained_scorer(small_memory_images, tmp_path),
            tmp_path / "eval",
            repeats=1,
            max_tasks=2,
            methods=["PA", "MART", "MART w/o Abstraction"],
            scene_encoder=str(untrained_scene_encoder(tmp_path / "encoder")),
            policy="mllm",
            abstraction="mllm",
            mllm={"base_url": ep.url, "model": "fake-vlm", "api_key_env": None, "success_detection": "mllm"},
            episode={"horizon_per_subtask": 2},
        )
        results = evaluate(cfg)
    finally:
        ep.close()
    assert all(r["n_episodes"] == 2 for by_m in results.values() for r in by_m.values())  # no infra errors dropped any episode
    usage = json.loads((tmp_path / "eval" / "mllm_usage.json").read_text())
    assert usage["mllm_requests"] == len(ep.requests) and usage["judge_calls"] > 0
    planning = [r["body"]["messages"][0]["content"][0]["text"] for r in ep.requests]
    planning = [t for t in planning if t.startswith("[planning]") and "No reference trajectory" not in t]
    assert any("1. Start (image); feedback:" in t and "2. Step" not in t for t in planning)  # MART: the MLLM's one milestone
    # the ablation: every step of the reference (images for an evenly spaced subset: mllm.max_images)
    assert any("2. Step 1" in t and "; feedback:" in t for t in planning)


def test_abstaining_hands_no_reference_when_the_none_item_wins():
    from mart_dist.retrieval.retrievers import Abstaining

    class Scores:  # stands in for MART's scorer: a fixed no-reference score
        def __init__(self, none):
            self.none = none

        def no_reference_score(self, query):
            return self.none

    memory = [_traj("a", "s0", "go to the red ball"), _traj("b", "s1", "open the door")]
    rap = SimilarityRetriever(image_weight=0.0)
    query = Query(_task(), "You see a red ball 1.", None)
    best = rap.rank(query, memory)[0]
    assert Abstaining(rap, Scores(best[1] + 1.0)).rank(query, memory)[0] == (None, best[1] + 1.0)
    kept = Abstaining(rap, Scores(best[1] - 1.0)).rank(query, memory)
    assert kept[0] == best and None not in [i for i, _ in kept]


LOST_NODE_KW = {"methods": ["PA", "RAP", "MART one-stage", "Oracle"], "retrieval": {"num_actors": 2, "num_cpus": 1.0}}


@pytest.fixture(scope="module")
def clean_evaluation(small_memory, tmp_path_factory):
    """(the scorer, an uninterrupted evaluation's folder) for the node-loss drills."""
    tmp = tmp_path_factory.mktemp("clean_evaluation")
    scorer = _untrained_scorer(small_memory, tmp)
    evaluate(_eval_cfg(small_memory, scorer, tmp / "clean", **LOST_NODE_KW))
    return scorer, tmp / "clean"


@pytest.mark.parametrize(
    "trigger, lost",
    [
        ("busy:RankingWorker.rank", "ray::RankingWorker.rank"),
        ("rollouts/plan.json&busy:EpisodeRunner.run_batch", "ray::EpisodeRunner.run_batch"),
    ],
    ids=["retrieval", "method-rollouts"],
)
def test_a_lost_node_changes_no_ranking_and_no_result(small_memory, clean_evaluation, tmp_path, trigger, lost):
    """The worker node of a 2-node cluster is lost while its actor ranks a task (retrieval), or
    while the methods' rollouts run; no capacity returns, so the survivor on the head does
    the rest: the rankings and the results equal an uninterrupted evaluation's."""
    from node_loss import run_drill

    scorer, clean = clean_evaluation
    cfg = _eval_cfg(small_memory, scorer, tmp_path / "eval", **LOST_NODE_KW).model_dump(mode="json")
    cfg["ray"] = {"num_actors": 2, "actor_num_cpus": 1.0}
    drill = run_drill("evaluate", cfg, trigger, tmp_path, node_returns=False)
    assert lost in drill["lost"], drill  # the phase's actor went with the node, mid-call
    for name in ("results.json", "results.md"):
        assert (tmp_path / "eval" / name).read_text() == (clean / name).read_text(), name
    ranked = lambda d: sorted(  # noqa: E731
        (r["protocol"], r["method"], r["task_id"], r["repeat"], r["rank"], r["reference_id"] or "")
        for r in schemas.read_table("retrievals", d / "retrievals.parquet").to_pylist()
    )
    assert ranked(tmp_path / "eval") == ranked(clean)


def test_a_stage1_prior_scorer_starts_at_stage1s_order_and_keeps_its_encoder(small_memory_images, tmp_path):
    """model.stage1_prior: score = head + a * s1 / tau. Untrained (head at zero, a = 1) the scorer
    ranks the memory exactly as stage 1 does; the cached engine plus the prior equals the training
    forward; a saved scorer reloads its a and refuses an encoder other than its own."""
    import torch

    from mart_dist.errors import InputError
    from mart_dist.images import decode_png
    from mart_dist.retrieval.data import encode
    from mart_dist.retrieval.local_model import build_local_model as build
    from mart_dist.retrieval.stage1.encoder import SceneEncoderRetriever, Stage1Prior, ViewEncoder, load_stage1, save_encoder

    torch.manual_seed(0)
    memory = schemas.read_records("memory", small_memory_images / "memory" / "test.parquet", Trajectory)
    tasks = {t.task_id: t for t in schemas.read_records("tasks", small_memory_images / "tasks" / "test.parquet", Task)}
    encoder = untrained_scene_encoder(tmp_path / "encoder")
    cfg_m = ScorerModelConfig(
        use_images=False, local=LocalModelConfig(**TINY), lora={"dropout": 0.0}, max_length=4096, stage1_prior=True
    )
    base = build(tmp_path / "base", [*(t.instruction for t in tasks.values()), TEXT], cfg_m.local)
    scorer, processor = build_scorer(str(base), cfg_m)
    with torch.no_grad():
        scorer.score_head.weight.zero_()
    prior = Stage1Prior(encoder)
    scorer_dir = save_scorer(scorer, processor, tmp_path / "scorer", str(base), cfg_m, prior)
    own = memory[0]
    query = Query(tasks[own.task_id], own.steps[0].feedback, decode_png(own.steps[0].image))
    stage1 = SceneEncoderRetriever(load_stage1(encoder)).rank(query, memory)
    untrained = MartRetriever(scorer_dir).rank(query, memory)
    assert [i for i, _ in untrained] == [i for i, _ in stage1]
    np.testing.assert_allclose([s for _, s in untrained], [s / 0.05 for _, s in stage1], rtol=1e-5)

    with torch.no_grad():  # a trained scorer: a head that reads the prompt, a weight other than 1
        scorer.score_head.weight.normal_(std=0.5)
        scorer.prior_weight.fill_(0.25)
    trained_dir = save_scorer(scorer, processor, tmp_path / "trained", str(base), cfg_m, prior)
    mart = MartRetriever(trained_dir)
    assert float(mart.scorer.prior_weight.detach()) == 0.25
    got = dict(mart.rank(query, memory))
    logits = prior.logits(query.image, memory).tolist()
    with torch.no_grad():
        forward = scorer.eval()(**encode(processor, mart.prompts(query, memory), 4096, logits)).numpy()
    np.testing.assert_allclose([got[t.traj_id] for t in memory], forward, atol=1e-4)
    assert [i for i, _ in mart.rank(query, memory)] != [i for i, _ in stage1]  # the head now counts

    save_encoder(ViewEncoder(), tmp_path / "other", {"images": "all", "seed": 1, "tau": 0.05}, [])
    with pytest.raises(InputError, match="trained with encoder"):
        MartRetriever(trained_dir, scene_encoder=tmp_path / "other")


def test_the_scene_encoder_eye_scores_alike_in_training_and_the_engine_and_travels_with_the_scorer(small_memory_images, tmp_path):
    """model.eye scene_encoder: each prompt image becomes one token per encoder view (o_1's panorama
    4) through a trained projector, stage 1's encoder frozen in eval mode;
    the engine's scores equal the training forward's; the saved scorer holds its encoder and
    reloads without the original."""
    import shutil

    import torch

    from mart_dist.images import decode_png
    from mart_dist.retrieval.data import encode

    torch.manual_seed(0)
    memory = schemas.read_records("memory", small_memory_images / "memory" / "test.parquet", Trajectory)
    tasks = {t.task_id: t for t in schemas.read_records("tasks", small_memory_images / "tasks" / "test.parquet", Task)}
    encoder = untrained_scene_encoder(tmp_path / "encoder")
    cfg_m = ScorerModelConfig(
        eye="scene_encoder", local=LocalModelConfig(**TINY), lora={"dropout": 0.0}, max_length=4096, max_milestone_images=2
    )
    base = build_local_model(tmp_path / "base", [*(t.instruction for t in tasks.values()), TEXT], cfg_m.local)
    scorer, processor = build_scorer(str(base), cfg_m, encoder)
    with torch.no_grad():
        scorer.score_head.weight.normal_(std=0.5)
        scorer.eye.projector[0].weight.normal_(std=0.5)
    own = memory[0]
    query = Query(tasks[own.task_id], own.steps[0].feedback, decode_png(own.steps[0].image))
    scorer_dir = save_scorer(scorer, processor, tmp_path / "scorer", str(base), cfg_m)
    shutil.rmtree(encoder)  # the scorer's folder is complete by itself
    mart = MartRetriever(scorer_dir)
    prompts = mart.prompts(query, memory)
    from mart_dist.retrieval.stage1.encoder import split_views

    assert scorer.eye.tokens(prompts[0].images[0]) == 4  # o_1's panorama: 4 headings
    assert all(scorer.eye.tokens(i) == len(split_views(i, 56)) for p in prompts for i in p.images)
    batch = encode(processor, prompts, 4096, eye=scorer.eye)
    assert "pixel_values" not in batch and (batch["input_ids"] == scorer.backbone.config.image_token_id).sum() == sum(
        scorer.eye.tokens(i) for p in prompts for i in p.images
    )
    with torch.no_grad():
        forward = scorer.eval()(**batch).numpy()
    got = dict(mart.rank(query, memory))
    np.testing.assert_allclose([got[t.traj_id] for t in memory], forward, atol=1e-4)
    # training: the projector learns, the encoder stays frozen and in eval mode
    scorer.train()
    assert not scorer.eye.encoder.training and scorer.eye.projector.training
    scorer(**encode(processor, prompts[:3], 4096, eye=scorer.eye)).sum().backward()
    assert scorer.eye.projector[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in scorer.eye.encoder.parameters())
    other = ScorerModelConfig(eye="scene_encoder", local=LocalModelConfig(**TINY))
    with pytest.raises(Exception, match="eye is stage 1's encoder"):
        build_scorer(str(base), other)
