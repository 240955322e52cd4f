"""The text_fusion scorer: frozen pretrained towers (the shipped all-MiniLM-L6-v2), a trained fusion."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mart_dist.config import ScorerModelConfig
from mart_dist.errors import InputError
from mart_dist.retrieval.data import Group, encode, load_groups
from mart_dist.retrieval.fusion import SHIPPED_TOWER, FusionEngine, load_featurizer, segments
from mart_dist.retrieval.prompting import Prompt
from mart_dist.retrieval.scorer import build_scorer, load_scorer, save_scorer
from mart_dist.train.loop import batch_loss, picked_srs

FUSION = {"backbone": "text_fusion", "template": "fusion", "lora": {"enabled": False}, "no_reference_item": False}


def _cfg(**over) -> ScorerModelConfig:
    return ScorerModelConfig.model_validate({**FUSION, "use_images": False, **over})


@pytest.fixture(scope="module")
def fusion_groups(small_memory, collected):
    train, val, _ = load_groups(small_memory, collected, _cfg(), 0, 0.34)
    return train, val


def _with_prior(groups: list[Group]) -> list[Group]:
    rng = np.random.default_rng(0)
    for g in groups:
        g.prior = rng.normal(0, 3, len(g.prompts)).tolist()
    return groups


def test_the_fusion_template_splits_into_segments_and_other_prompts_are_named():
    p = Prompt("<task> go to the red ball <obs> You see: red ball 1 <ref> go to the box <image> <m> Start. x <m> Take y", [])
    assert segments(p) == ("go to the red ball", "You see: red ball 1", "go to the box", ["Start. x", "Take y"])
    with pytest.raises(InputError, match="'fusion' template"):
        segments(Prompt("task go to red_ball now ref go to box score", []))


def test_config_refuses_what_the_fusion_cannot_do():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="set lora.enabled: false"):
        ScorerModelConfig.model_validate({**FUSION, "lora": {"enabled": True}})
    with pytest.raises(ValidationError, match="not template 'compact'"):
        ScorerModelConfig.model_validate({**FUSION, "template": "compact"})
    with pytest.raises(ValidationError, match="multiple of fusion.heads"):
        ScorerModelConfig.model_validate({**FUSION, "fusion": {"dim": 30, "heads": 4}})


def test_the_tower_is_the_shipped_minilm_and_embeds_each_text_once():
    """The tower's vectors are what sentence-transformers gives for the same package (RAP's)."""
    from mart_dist.retrieval.similarity import text_embeddings

    tower = load_featurizer(SHIPPED_TOWER, _cfg()).tower
    texts = ["go to the red ball", "open the grey door", "go to the red ball"]
    calls = []
    original = tower.model.forward
    tower.model.forward = lambda *a, **k: calls.append(1) or original(*a, **k)
    try:
        first = tower.embed(texts)
        again = tower.embed(texts[:2])
    finally:
        tower.model.forward = original
    assert len(calls) == 1 and np.array_equal(first[:2], again) and np.array_equal(first[0], first[2])
    reference = text_embeddings(texts)
    assert np.allclose((first * reference).sum(-1), 1.0, atol=1e-4)


def test_the_untrained_scorer_ranks_as_stage1_and_training_moves_the_fusion(fusion_groups, small_memory, collected):
    train, _ = fusion_groups
    train = _with_prior(train)
    cfg = _cfg(stage1_prior=True)
    torch.manual_seed(0)
    scorer, featurizer = build_scorer(SHIPPED_TOWER, cfg)
    g = train[0]
    batch = encode(featurizer, g.prompts, cfg.max_length, g.prior)
    assert torch.allclose(scorer(**batch), torch.tensor(g.prior), atol=1e-6)  # w = 0, a = 1: stage 1's logit
    from mart_dist.config import TrainRetrieverConfig

    tcfg = TrainRetrieverConfig.model_validate(
        {"memory_dir": str(small_memory), "collect_dir": str(collected), "output_dir": "x", "model": cfg.model_dump()}
        | {"scene_encoder": "enc", "mlflow": {"enabled": False}}
    )
    opt = torch.optim.Adam([p for p in scorer.parameters() if p.requires_grad], lr=1e-2)
    fusion_before = scorer.backbone.query_in.weight.detach().clone()
    for _ in range(3):
        opt.zero_grad()
        loss, _ = batch_loss(scorer, featurizer, train[:2], tcfg)
        loss.backward()
        opt.step()
    assert not torch.equal(fusion_before, scorer.backbone.query_in.weight)  # the fusion trains once the head is non-zero
    assert not torch.allclose(scorer(**batch), torch.tensor(g.prior), atol=1e-3)


def test_a_saved_fusion_scorer_reloads_to_the_same_scores_without_the_tower_weights(fusion_groups, tmp_path):
    train, _ = fusion_groups
    cfg = _cfg()
    torch.manual_seed(1)
    scorer, featurizer = build_scorer(SHIPPED_TOWER, cfg)
    with torch.no_grad():
        torch.nn.init.normal_(scorer.score_head.weight, std=0.1)
    out = save_scorer(scorer, featurizer, tmp_path / "scorer", SHIPPED_TOWER, cfg)
    size = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    assert size < 5e6, f"{size} bytes: the tower's 90 MB must not be in a scorer folder"
    loaded, loaded_featurizer, loaded_cfg = load_scorer(out)
    prompts = [p for g in train for p in g.prompts]
    with torch.no_grad():
        want = scorer.eval()(**encode(featurizer, prompts, cfg.max_length)).numpy()
    got = FusionEngine(loaded, loaded_featurizer, batch_size=3).scores(prompts)  # the retriever's path, in batches
    assert loaded_cfg.backbone == "text_fusion" and np.allclose(got, want, atol=1e-5) and np.ptp(want) > 0


def test_a_random_tower_is_the_same_architecture_untrained():
    pretrained = load_featurizer(SHIPPED_TOWER, _cfg()).tower
    random = load_featurizer(SHIPPED_TOWER, _cfg(fusion={"tower": "random"})).tower
    assert pretrained.identity != random.identity and pretrained.dim == random.dim
    a, b = pretrained.embed(["go to the red ball"]), random.embed(["go to the red ball"])
    assert a.shape == b.shape and not np.allclose(a, b, atol=1e-2)


def test_the_pick_metric_counts_every_task_under_both_protocols():
    def group(srs, own):
        return Group("t", "s", [f"r{i}" for i in range(len(srs))], srs, [], own=own)

    groups = [group([0.9, 0.2, 0.5], [True, False, False]), group([0.0, 1.0], [False, False])]
    scores = [np.array([3.0, 1.0, 2.0]), np.array([0.5, 0.1])]
    out = picked_srs(scores, groups)
    assert out["val_with_own_pick_sr"] == pytest.approx((0.9 + 0.0) / 2)
    assert out["val_novel_task_pick_sr"] == pytest.approx((0.5 + 0.0) / 2)  # own left out: the next best pick
    assert out["val_pick_sr"] == pytest.approx((0.45 + 0.25) / 2)
    assert math.isnan(picked_srs([np.zeros(1)], [group([0.3], [True])])["val_novel_task_pick_sr"])


def test_the_eye_adds_stage1_views_to_both_sides_and_its_projector_learns(small_memory_images, tmp_path):
    """model.eye scene_encoder: o_1's views join the query tokens, the milestone images' views the
    candidate's; the projector gets a gradient once the head is non-zero, and the scorer saves it."""
    from conftest import untrained_scene_encoder

    from mart_dist import schemas
    from mart_dist.abstraction import MilestoneAbstractor
    from mart_dist.records import Task, Trajectory
    from mart_dist.retrieval.data import reference_prompt, start_observations  # noqa: F401
    from mart_dist.retrieval.prompting import load_template

    encoder = untrained_scene_encoder(tmp_path / "encoder")
    cfg = _cfg(use_images=True, eye="scene_encoder", max_milestone_images=2)
    memory = schemas.read_records("memory", small_memory_images / "memory" / "train.parquet", Trajectory)
    task = {t.task_id: t for t in schemas.read_records("tasks", small_memory_images / "tasks" / "train.parquet", Task)}[
        memory[0].task_id
    ]
    from mart_dist.retrieval.data import read_only_image

    o1 = read_only_image(memory[0].steps[0].image)
    template, abstractor = load_template("fusion"), MilestoneAbstractor()
    prompts = [reference_prompt(template, task, memory[0].steps[0].feedback, o1, r, abstractor, cfg) for r in memory[:4]]
    torch.manual_seed(0)
    scorer, featurizer = build_scorer(SHIPPED_TOWER, cfg, encoder)
    batch = encode(featurizer, prompts, cfg.max_length, eye=scorer.eye)
    assert len(batch["eye_images"]) == 4 and all(len(q) == 1 and len(c) == 2 for q, c in batch["eye_images"])
    with torch.no_grad():
        torch.nn.init.normal_(scorer.score_head.weight, std=0.1)
    blind = scorer(**{k: v for k, v in batch.items() if k != "eye_images"})
    seeing = scorer(**batch)
    assert not torch.allclose(blind, seeing)
    seeing.sum().backward()
    assert scorer.eye.projector[0].weight.grad.abs().sum() > 0
    out = save_scorer(scorer, featurizer, tmp_path / "scorer", SHIPPED_TOWER, cfg)
    loaded, loaded_featurizer, _ = load_scorer(out)
    with torch.no_grad():
        again = loaded(**encode(loaded_featurizer, prompts, cfg.max_length, eye=loaded.eye))
    assert torch.allclose(again, seeing.detach(), atol=1e-5)


def test_the_towers_vectors_persist_across_processes_in_whole_shards(tmp_path, monkeypatch):
    """A second tower of the same identity embeds nothing its predecessor stored; a half-written
    temp file is never read; another identity (a random tower) has its own folder."""
    monkeypatch.setenv("MART_CACHE", str(tmp_path))
    from mart_dist.retrieval.fusion import TextTower

    first = TextTower(SHIPPED_TOWER)
    texts = ["go to the red ball", "open the grey door"]
    want = first.embed(texts)
    first.store.flush()
    (first.store.folder / ".junk.npz.123.tmp").write_bytes(b"half a shard")
    second = TextTower(SHIPPED_TOWER)
    second.model.forward = lambda *a, **k: pytest.fail("a stored vector was embedded again")
    assert np.array_equal(second.embed(texts), want)
    assert TextTower(SHIPPED_TOWER, init="random").store.folder != first.store.folder


def test_calibrating_the_prior_weight_lowers_the_training_loss_and_keeps_stage1s_order(fusion_groups):
    import copy

    from mart_dist.train.loop import calibrate_prior_weight, score_groups

    rng = np.random.default_rng(3)
    train = [copy.copy(g) for g in fusion_groups[0] + fusion_groups[1]]
    for g in train:  # an over-confident prior: right in direction on most pairs, far too sharp
        g.srs = rng.uniform(0, 1, len(g.prompts)).tolist()
        g.pairs = [(i, j) for i, a in enumerate(g.srs) for j, b in enumerate(g.srs) if a > b]
        g.prior = [10.0 * (sr + rng.normal(0, 0.4)) for sr in g.srs]
    scorer, featurizer = build_scorer(SHIPPED_TOWER, _cfg(stage1_prior=True))

    def loss(a):
        return np.mean([np.logaddexp(0, -a * (g.prior[w] - g.prior[lo])) for g in train for w, lo in g.pairs])

    before = score_groups(scorer, featurizer, train, 1024)
    a = calibrate_prior_weight(scorer, featurizer, train, 1024)
    after = score_groups(scorer, featurizer, train, 1024)
    assert 0 < a < 1 and float(scorer.prior_weight) == pytest.approx(a)
    assert loss(a) < loss(1.0) and loss(a) <= min(loss(a * 0.8), loss(a * 1.25))
    assert all((np.argsort(x) == np.argsort(y)).all() for x, y in zip(before, after))


def test_pairs_within_stage1s_top_k_keep_only_what_the_reranker_sees():
    from mart_dist.retrieval.data import within_stage1_top

    g = Group("t", "s", ["a", "b", "c", "d"], [1.0, 0.5, 0.0, 0.2], [], pairs=[(0, 1), (0, 2), (1, 2), (3, 2), (0, 3)])
    g.prior = [3.0, 1.0, 2.0, -5.0]  # top-3 by stage 1: a, c, b
    assert within_stage1_top(g, 3).pairs == [(0, 1), (0, 2), (1, 2)]


def test_pairs_within_stage1s_top_need_the_prior(tmp_path):
    from pydantic import ValidationError

    from mart_dist.config import TrainRetrieverConfig

    base = {"memory_dir": "m", "collect_dir": "c", "output_dir": "o", "model": {**FUSION, "use_images": False}}
    with pytest.raises(ValidationError, match="pairs_within_stage1_top ranks by stage 1"):
        TrainRetrieverConfig.model_validate({**base, "optim": {"pairs_within_stage1_top": 6}})


@pytest.mark.parametrize("pipeline", ["pipeline.yaml", "pipeline_grey.yaml"])
def test_the_default_pipelines_pretrained_scorer_ships_under_its_config_hash(pipeline):
    """The pretrain stage of jobs/pipeline.yaml, and of its grey variant, finds its scorer in the
    package (a fresh clone collects and trains nothing there): named by the interaction's and the
    training's hashes, holding that model config and stage 1's encoder; for the coloured default,
    `mart pretrain-retriever` on its own job config (with an empty cache) reproduces it."""
    import json

    from mart_dist.config import load_config
    from mart_dist.jobs.pipeline import PipelineConfig, stage_configs
    from mart_dist.jobs.pretrain import SHIPPED, pretrained_dir, shipped_name
    from mart_dist.jobs.scene_encoder import SHIPPED as ENCODERS
    from mart_dist.retrieval.scorer import PRIOR_FILE, read_meta
    from mart_dist.retrieval.stage1.encoder import config_hash

    stages = stage_configs(load_config(Path(__file__).resolve().parent.parent / "jobs" / pipeline, PipelineConfig))
    encoder = config_hash(stages["encoder"].identity())
    pretrain = stages["pretrain"].model_copy(update={"scene_encoder": ENCODERS / encoder})
    shipped = SHIPPED / shipped_name(pretrained_dir(pretrain))
    assert (shipped / "summary.json").exists(), f"{shipped.name} is not shipped"
    assert read_meta(shipped / "scorer")["model"] == pretrain.model.model_dump(mode="json")
    assert json.loads((shipped / "scorer" / PRIOR_FILE).read_text())["encoder_hash"] == encoder
    size = sum(f.stat().st_size for f in shipped.rglob("*") if f.is_file())
    assert size < 3e6, f"the shipped scorer is {size} bytes"
    from mart_dist.config import PretrainConfig

    if pipeline != "pipeline.yaml":
        return
    job = load_config(Path(__file__).resolve().parent.parent / "jobs" / "pretrain_retriever_interaction.yaml", PretrainConfig)
    assert shipped_name(pretrained_dir(job)) == shipped.name  # the job config reproduces the shipped scorer


def test_a_shipped_pretrained_scorer_is_used_without_collecting_or_training(tmp_path, monkeypatch):
    """The pretrain stage finds the scorer shipped for its config: it is copied into the cache
    (whole, by a rename) and handed to the run; nothing is collected or trained. `ship` writes
    one without this machine's paths."""
    import json

    from conftest import untrained_scene_encoder

    from mart_dist.config import PretrainConfig
    from mart_dist.jobs import pretrain

    encoder = untrained_scene_encoder(tmp_path / "encoder")
    cfg = PretrainConfig.model_validate(
        {
            "output_dir": str(tmp_path / "run"),
            "labels": "interaction",
            "scene_encoder": str(encoder),
            "cache_dir": str(tmp_path / "cache"),
            "model": {**FUSION, "use_images": False, "stage1_prior": True},
            "mlflow": {"enabled": False},
        }
    )
    trained = pretrain.pretrained_dir(cfg)  # a finished pretraining elsewhere: the one to ship
    scorer, featurizer = build_scorer(SHIPPED_TOWER, cfg.model)
    from mart_dist.retrieval.stage1.encoder import Stage1Prior

    save_scorer(scorer, featurizer, trained / "scorer", SHIPPED_TOWER, cfg.model, Stage1Prior(encoder))
    (trained / "scorer" / "mlflow_run_id.txt").write_text("abc")
    (trained / "learning_curve.png").write_bytes(b"png")
    (trained / "summary.json").write_text(json.dumps({"train_tasks": 3, "mlflow_run_id": "abc", "model_uri": "runs:/abc"}))
    monkeypatch.setattr(pretrain, "SHIPPED", tmp_path / "shipped")
    shipped = pretrain.ship(trained)
    assert shipped.name == pretrain.shipped_name(trained) and not (shipped / "scorer" / "mlflow_run_id.txt").exists()
    assert json.loads((shipped / "summary.json").read_text()) == {"train_tasks": 3}
    assert json.loads((shipped / "scorer" / "stage1_prior.json").read_text())["scene_encoder"] == "scene_encoder"

    import shutil

    shutil.rmtree(tmp_path / "cache")  # a fresh clone: no cache
    monkeypatch.setattr(pretrain, "interaction_data", lambda cfg: pytest.fail("collected although a scorer is shipped"))
    assert pretrain.pretrain_retriever(cfg) == {"train_tasks": 3}
    assert (pretrain.pretrained_dir(cfg) / "summary.json").exists()
    loaded, _, _ = load_scorer(tmp_path / "run" / "pretrain_retriever" / "scorer")
    assert loaded.prior_weight is not None
