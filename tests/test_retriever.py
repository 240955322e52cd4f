"""The retriever: pooling, prompts, losses, save/load, and Ray Train runs (DDP and DeepSpeed)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mart_dist import schemas
from mart_dist.config import ScorerModelConfig, TrainRetrieverConfig
from mart_dist.jobs.train import train_retriever
from mart_dist.records import Task
from mart_dist.retrieval.data import DataError, encode, load_groups
from mart_dist.retrieval.local_model import build_local_model
from mart_dist.retrieval.scorer import build_scorer, last_token_index, load_scorer, save_scorer
from mart_dist.train.loop import NonFiniteLoss, Ranks, _check_finite, batch_loss, evaluate


def _train_cfg(small_memory, collected, out, **over) -> TrainRetrieverConfig:
    base = {
        "memory_dir": str(small_memory),
        "collect_dir": str(collected),
        "output_dir": str(out),
        "model": {"lora": {"dropout": 0.0}, "local": {"hidden": 32, "intermediate": 64, "layers": 1}},
        "optim": {"epochs": 1, "tasks_per_batch": 2, "val_fraction": 0.34},
        "distributed": {"num_workers": 2, "cpus_per_worker": 0.5, "in_process_below": 0},  # Ray Train's worker group
        "mlflow": {"enabled": False},
        "similarity_baseline": False,
    }
    for k, v in over.items():
        base[k] = {**base.get(k, {}), **v} if isinstance(v, dict) else v
    return TrainRetrieverConfig.model_validate(base)


@pytest.fixture(scope="module")
def groups(small_memory, collected):
    cfg = ScorerModelConfig()
    train, val, _ = load_groups(small_memory, collected, cfg, 0, 0.34)
    return train, val


@pytest.fixture(scope="module")
def base_dir(groups, tmp_path_factory):
    train, val = groups
    cfg = ScorerModelConfig(local={"hidden": 32, "intermediate": 64, "layers": 1})
    return build_local_model(tmp_path_factory.mktemp("base"), [p.text for g in train + val for p in g.prompts], cfg.local)


def test_training_data_decodes_o1_once_and_every_group_is_made_one_way(small_memory, collected, tmp_path, monkeypatch):
    from mart_dist.retrieval import data

    calls = []
    real = data.start_observations
    monkeypatch.setattr(data, "start_observations", lambda *a, **k: calls.append(a) or real(*a, **k))
    cfg = _train_cfg(small_memory, collected, tmp_path / "r", model={"no_reference_item": True})
    train, val, starts = data.training_data(cfg)
    assert len(calls) == 1 and set(starts) >= {g.task_id for g in train + val}
    deploy = data.deployment_groups(small_memory, starts, val, cfg.model)
    text_only = data.deployment_groups(small_memory, None, val, cfg.model)
    fields = ("ref_ids", "srs", "ref_instructions", "ref_scenes", "seen_target", "own")
    for g in train + val + deploy + text_only:
        assert len({len(getattr(g, f)) for f in fields}) == 1, g.task_id  # one entry per item in every field
    for d, t in zip(deploy, text_only):  # the text baseline's groups: everything but the prompts
        assert len(d.prompts) == len(d.ref_ids) and t.prompts == []
        assert [getattr(d, f) for f in fields if f != "srs"] == [getattr(t, f) for f in fields if f != "srs"]
        assert [r for r, own in zip(d.ref_ids, d.own) if own] == [r for r in d.ref_ids if r.startswith(f"{d.task_id}-")]
    assert any(any(d.own) for d in deploy)


def test_split_is_by_scene_and_pairs_index_items(groups):
    train, val = groups
    assert train and val and not {g.scene_id for g in train} & {g.scene_id for g in val}
    for g in train + val:
        assert len(g.prompts) == len(g.ref_ids) == len(g.srs)
        assert all(g.srs[w] > g.srs[lo] for w, lo in g.pairs)
        assert g.prompts[0].text.startswith("task ") and len(g.prompts[0].images) <= 3  # o_1 + 2 milestones


def test_last_token_index_left_and_right():
    mask = torch.tensor([[1, 1, 1, 0, 0], [0, 0, 1, 1, 1], [1, 1, 1, 1, 1]])
    assert last_token_index(mask).tolist() == [2, 4, 4]


def test_scores_identical_with_left_and_right_padding(groups, base_dir):
    train, _ = groups
    cfg = ScorerModelConfig(lora={"dropout": 0.0})
    model, proc = build_scorer(str(base_dir), cfg)
    model.eval()
    prompts = train[0].prompts[:3] + [train[1].prompts[0]]
    lengths = {len(p.text.split()) for p in prompts}
    assert len(lengths) > 1  # padding really happens
    right = model(**encode(proc, prompts, 4096))
    proc.tokenizer.padding_side = "left"
    left_batch = encode(proc, prompts, 4096)
    proc.tokenizer.padding_side = "right"
    assert (left_batch["attention_mask"][:, 0] == 0).any()
    torch.testing.assert_close(model(**left_batch), right, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("stage1_prior", [False, True])
def test_pairwise_and_listwise_give_same_loss_and_gradients(groups, base_dir, small_memory, collected, tmp_path, stage1_prior):
    train, _ = groups
    if stage1_prior:  # each item's stage-1 logit (what training_data attaches): any numbers will do here
        rng = np.random.default_rng(0)
        train = [dataclasses.replace(g, prior=rng.normal(size=len(g.prompts)).tolist()) for g in train]
    model_over = {"stage1_prior": True, "no_reference_item": False} if stage1_prior else {}
    results = {}
    for form in ("pairwise", "listwise"):
        cfg = _train_cfg(
            small_memory,
            collected,
            tmp_path,
            optim={"loss": form, "center_rewards_coefficient": 0.01, "margin_scale": 0.5},
            model={**model_over, "lora": {"dropout": 0.0}},
            **({"scene_encoder": str(tmp_path / "encoder")} if stage1_prior else {}),
        )
        torch.manual_seed(0)
        model, proc = build_scorer(str(base_dir), cfg.model)
        loss, n = batch_loss(model, proc, train[:2], cfg)
        loss.backward()
        grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.requires_grad}
        results[form] = (loss.detach(), grads, n)
    (lp, gp, n_pair), (ll, gl, n_list) = results["pairwise"], results["listwise"]
    torch.testing.assert_close(lp, ll, atol=1e-6, rtol=1e-5)
    assert gp.keys() == gl.keys() and any("lora" in k for k in gp) and any("score_head" in k for k in gp)
    assert ("prior_weight" in gp) == stage1_prior and (not stage1_prior or float(gp["prior_weight"]) != 0.0)
    for k in gp:
        torch.testing.assert_close(gp[k], gl[k], atol=1e-6, rtol=1e-4)
    assert n_list == sum(len(g.prompts) for g in train[:2]) < n_pair == 2 * sum(len(g.pairs) for g in train[:2])


def test_saved_adapter_and_head_reload_to_identical_scores(groups, base_dir, tmp_path):
    train, _ = groups
    cfg = ScorerModelConfig(lora={"dropout": 0.0}, train_projector=True)
    model, proc = build_scorer(str(base_dir), cfg)
    with torch.no_grad():  # make the trained parts differ from init
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)
    model.eval()
    batch = encode(proc, train[0].prompts, 4096)
    before = model(**batch)
    save_scorer(model, proc, tmp_path / "scorer", str(base_dir), cfg)
    loaded, proc2, cfg2 = load_scorer(tmp_path / "scorer")
    assert cfg2 == cfg
    torch.testing.assert_close(loaded(**encode(proc2, train[0].prompts, 4096)), before, atol=0, rtol=0)


def test_evaluate_metrics():
    from mart_dist.retrieval.data import Group

    g = Group("t", "s", ["a", "b", "c"], [1.0, 0.5, 0.0], [None] * 3, [(0, 1), (0, 2), (1, 2)])
    m = evaluate([np.array([0.0, 1.0, -1.0])], [g], 0.5)
    assert m["val_pair_acc"] == pytest.approx(2 / 3) and m["val_decisive_pairs"] == 3
    assert m["val_top1_regret"] == pytest.approx(0.5)  # picks b (SR 0.5), best is 1.0


def test_non_finite_loss_is_an_error():
    _check_finite(torch.tensor(0.3), Ranks([0], 1, None), 0, 0)
    with pytest.raises(NonFiniteLoss, match="non-finite loss at epoch 2, step 5"):
        _check_finite(torch.tensor(float("nan")), Ranks([0, 1], 2, None), 1, 5)


def test_degenerate_pairs_fail_before_any_worker(small_memory, collected, tmp_path):
    bad = tmp_path / "collect"
    shutil.copytree(collected, bad)
    schemas.write_table("pairs", [], bad / "pairs.parquet")
    with pytest.raises(DataError, match="no preference pairs"):
        train_retriever(_train_cfg(small_memory, bad, tmp_path / "out"))
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def ddp_run(ray_local, small_memory, collected, tmp_path_factory):
    """One Ray Train run on a 2-worker group, tracked in MLflow: 1 epoch, then rerun with 2, which
    resumes from the epoch-1 checkpoint. LoRA dropout is on and the learning rate constant, so
    the resumed run is the 2-epoch run that the in-process path must equal bit for bit.
    Returns (its folder, tracking URI, config, first summary, resumed summary)."""
    tmp_path = tmp_path_factory.mktemp("ddp")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = _train_cfg(
        small_memory,
        collected,
        tmp_path / "retriever",
        model={"lora": {"dropout": 0.1}},
        optim={"scheduler": "constant", "warmup_ratio": 0.0},
        mlflow={"enabled": True, "tracking_uri": uri, "experiment": "r"},
        similarity_baseline=True,
    )
    s1 = train_retriever(cfg)
    s2 = train_retriever(cfg.model_copy(update={"optim": cfg.optim.model_copy(update={"epochs": 2})}))
    return tmp_path, uri, cfg, s1, s2


def test_ddp_training_tracks_in_mlflow_and_resumes(ddp_run):
    tmp_path, uri, cfg, s1, s2 = ddp_run
    run_id = (tmp_path / "retriever" / "mlflow_run_id.txt").read_text()
    assert s1["mlflow_run_id"] == run_id == (tmp_path / "retriever" / "scorer" / "mlflow_run_id.txt").read_text()
    import mlflow

    client = mlflow.MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.data.params["optim.loss"] == "listwise" and run.data.params["distributed.num_workers"] == "2"
    assert "text_sim_val_pair_acc" in run.data.metrics
    # the rerun with more epochs resumed from the epoch-1 checkpoint, in the same MLflow run
    assert s2["mlflow_run_id"] == run_id and s2["resumed_from_epochs"] == [1]
    assert [m.step for m in client.get_metric_history(run_id, "val_decisive_acc")] == [0, 1, 2]  # untrained, epochs 1-2
    assert [m.step for m in client.get_metric_history(run_id, "train_loss")] == [1, 2]  # epoch 1 not redone
    assert s2["final"]["step"] == 2 * s1["final"]["step"]
    _check_the_logged_model(s2["model_uri"], run_id, uri, cfg, tmp_path / "retriever" / "scorer")


def test_in_process_training_equals_the_two_worker_group_and_resumes(ddp_run, small_memory, collected, tmp_path):
    """``distributed.in_process_below``: both ranks of a 2-worker DDP run in the driver's process,
    each on its own RNG stream (LoRA dropout on), their gradients averaged as DDP's all-reduce does:
    the same scorer, bit for bit, and the same validation history as Ray Train's worker group. Both
    runs trained 1 epoch and were rerun with 2: each resumed from its own checkpoint."""
    from safetensors.torch import load_file

    group_dir, _, _, _, group = ddp_run
    over = {"model": {"lora": {"dropout": 0.1}}, "optim": {"epochs": 2, "scheduler": "constant", "warmup_ratio": 0.0}}
    here_cfg = _train_cfg(small_memory, collected, tmp_path / "here", distributed={"in_process_below": 10_000}, **over)
    first = train_retriever(here_cfg.model_copy(update={"optim": here_cfg.optim.model_copy(update={"epochs": 1})}))
    here = train_retriever(here_cfg)
    assert not (tmp_path / "here" / "ray_train" / "train").exists()  # no worker group ran
    assert first["final"]["epoch"] == 1 and here["resumed_from_epochs"] == [1] == group["resumed_from_epochs"]
    timing = {"items_per_s", "train_seconds"}
    assert {k: v for k, v in here["final"].items() if k not in timing} == {
        k: group["final"][k] for k in here["final"] if k not in timing
    }
    assert {k: v for k, v in here["history"].items() if k not in timing} == {
        k: v for k, v in group["history"].items() if k not in timing
    }
    for f in sorted((group_dir / "retriever" / "scorer").glob("*.safetensors")):
        a, b = load_file(f), load_file(tmp_path / "here" / "scorer" / f.name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), f.name


def _check_the_logged_model(model_uri, run_id, uri, cfg, scorer_dir):
    """The scorer as an MLflow pyfunc model of the run that trained it: a signature, an input
    example, and the scores the MART retriever gives the same query and candidates."""
    import mlflow

    from mart_dist.images import decode_png
    from mart_dist.jobs.train import _example_query
    from mart_dist.retrieval.registry import query_rows
    from mart_dist.retrieval.retrievers import MartRetriever, Query
    from mart_dist.tracking import tracking_store

    task, feedback, image, refs = _example_query(cfg)
    with tracking_store(uri):  # not mlflow.set_tracking_uri: it would leave the store to later tests
        info = mlflow.models.get_model_info(model_uri)
        model = mlflow.pyfunc.load_model(model_uri)
    assert info.run_id == run_id and {i.name for i in info.signature.inputs} == {"task", "feedback", "start_image", "reference"}
    assert info.saved_input_example_info is not None
    scores = model.predict(query_rows(task, feedback, image, refs))["score"].tolist()
    expected = dict(MartRetriever(scorer_dir).rank(Query(task, feedback, decode_png(image) if image else None), refs))
    assert len(refs) == 2 and scores == [expected[t.traj_id] for t in refs]


def test_two_worker_ddp_full_fine_tuning(ray_local, small_memory, collected, tmp_path):
    """Full fine-tuning on 2 DDP workers: parameters that never reach the score (the vision
    tower's post-layernorm) are frozen up front, so DDP's reduction does not wait for them."""
    cfg = _train_cfg(small_memory, collected, tmp_path / "retriever", model={"lora": {"enabled": False}})
    s = train_retriever(cfg)
    assert s["final"]["epoch"] == 1 and np.isfinite(s["final"]["train_loss"])
    loaded, _, loaded_cfg = load_scorer(tmp_path / "retriever" / "scorer")
    assert not loaded_cfg.lora.enabled and (tmp_path / "retriever" / "scorer" / "backbone.safetensors").exists()


def test_freeze_unused_finds_exactly_what_gets_no_gradient(groups, base_dir):
    from mart_dist.retrieval.scorer import freeze_unused

    train, _ = groups
    cfg = ScorerModelConfig(lora={"enabled": False}, local={"hidden": 32, "intermediate": 64, "layers": 1})
    model, processor = build_scorer(str(base_dir), cfg)
    batch = encode(processor, train[0].prompts, cfg.max_length)
    frozen = freeze_unused(model, batch)
    assert frozen and all("vision_tower" in n for n in frozen)
    model(**batch).sum().backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


def test_deepspeed_zero2_training_on_cpu(ray_local, small_memory, collected, tmp_path):
    pytest.importorskip("deepspeed")
    cfg = _train_cfg(small_memory, collected, tmp_path / "retriever", distributed={"strategy": "deepspeed", "zero_stage": 2})
    s = train_retriever(cfg)
    assert s["final"]["epoch"] == 1 and np.isfinite(s["final"]["train_loss"])
    assert (tmp_path / "retriever" / "scorer" / "score_head.safetensors").exists()
    meta = json.loads((tmp_path / "retriever" / "scorer" / "scorer.json").read_text())
    assert meta["model"]["backbone"] == "llava"


def test_exploding_training_stops_with_a_clear_error(ray_local, small_memory, collected, tmp_path):
    """Epoch 1 trains and checkpoints; its weights are then poisoned, so the resumed epoch 2 blows
    up: the job names the cause and the epoch-1 checkpoint stays the latest."""
    from mart_dist.jobs.train import TrainingFailed
    from mart_dist.train.loop import STATE_FILE

    cfg = _train_cfg(small_memory, collected, tmp_path / "retriever", distributed={"num_workers": 1, "cpus_per_worker": 1})
    train_retriever(cfg)
    (state_path,) = sorted((tmp_path / "retriever" / "ray_train").rglob(STATE_FILE))
    state = torch.load(state_path, weights_only=False)
    state["trainable"] = {k: torch.full_like(v, float("nan")) for k, v in state["trainable"].items()}
    torch.save(state, state_path)
    with pytest.raises(TrainingFailed, match=r"NonFiniteLoss: non-finite loss at epoch 2, step \d+"):
        train_retriever(cfg.model_copy(update={"optim": cfg.optim.model_copy(update={"epochs": 2})}))
    ckpts = sorted((tmp_path / "retriever" / "ray_train").rglob(STATE_FILE))
    assert ckpts == [state_path] and torch.load(ckpts[-1], weights_only=False)["epoch"] == 1


def test_trap_pairs_are_same_scene_vs_other_scene_same_instruction():
    from mart_dist.retrieval.data import Group

    g = Group(
        "t",
        "s1",
        ["own", "trap", "other"],
        [1.0, 0.0, 0.5],
        [None] * 3,
        [(0, 1), (0, 2), (2, 1)],
        targets=["red ball"],
        instruction="go to the red ball",
        ref_instructions=["go to the red ball", "go to the red ball", "open the door"],
        ref_scenes=["s1", "s2", "s1"],
    )
    assert g.trap_pairs() == [True, False, True]
    m = evaluate([np.array([0.0, 1.0, 0.5])], [g], 0.5)  # ranks the trap first
    assert m["val_trap_acc"] == 0.0 and m["val_trap_pairs"] == 2 and m["val_pair_acc"] == 0.0


def test_groups_hold_a_no_reference_item_paired_by_sr(groups):
    from mart_dist.retrieval.data import NONE_ID

    train, val = groups
    for g in train + val:
        assert g.ref_ids.count(NONE_ID) == 1 and g.ref_ids[-1] == NONE_ID
        none = len(g.ref_ids) - 1
        with_none = [(w, l_) for w, l_ in g.pairs if none in (w, l_)]
        assert len(with_none) == sum(s != g.srs[none] for s in g.srs[:-1])
        assert all(g.srs[w] > g.srs[l_] for w, l_ in g.pairs)
        assert "ref none" in g.prompts[none].text and " m " not in g.prompts[none].text  # no milestones


def test_deployment_metrics_rank_the_whole_memory_under_both_protocols():
    from mart_dist.retrieval.data import Group
    from mart_dist.train.loop import deployment_metrics

    g = Group(
        "t",
        "s1",
        ["own", "sib", "trap"],
        [1.0, float("nan"), 0.0],
        [None] * 3,
        [],
        ref_scenes=["s1", "s1", "s2"],
        seen_target=[True, False, False],
        own=[True, False, False],
    )
    m = deployment_metrics([np.array([2.0, 0.5, 1.0])], [g])  # own first, then the trap
    assert m["val_with_own_top1_same_scene"] == 1.0 and m["val_with_own_top1_saw_target"] == 1.0
    assert m["val_with_own_top1_probed_sr"] == 1.0 and m["val_own_rank"] == 0.0
    assert m["val_novel_task_top1_same_scene"] == 0.0 and m["val_novel_task_top1_probed_sr"] == 0.0  # the trap wins


def test_pretraining_on_generated_scenes_then_fine_tuning_from_it(ray_local, small_memory, collected, tmp_path):
    """pretrain-retriever builds its own memory of other scenes, trains the whole scorer on the
    generator's labels, and train-retriever with model.init_from starts from those weights."""
    from mart_dist.config import PretrainConfig
    from mart_dist.jobs.pretrain import pretrain_retriever, pretrained_scorer
    from mart_dist.retrieval.data import generated_groups

    tiny = {"hidden": 32, "intermediate": 64, "layers": 1}
    cfg = PretrainConfig.model_validate(
        {
            "output_dir": str(tmp_path / "pre"),
            "benchmark": {"seed": 1000003, "train_scenes": 4, "test_scenes": 1, "tasks_per_scene": 3},
            "references_per_task": 4,
            "model": {"lora": {"enabled": False}, "no_reference_item": False, "local": tiny},
            "optim": {"epochs": 1, "tasks_per_batch": 2, "val_fraction": 0.25},
            "distributed": {"num_workers": 2, "cpus_per_worker": 0.5},
            "ray": {"num_actors": 2, "actor_num_cpus": 0.5},
            "mlflow": {"enabled": False},
        }
    )
    summary = pretrain_retriever(cfg)
    assert summary["final"]["epoch"] == 1 and "val_novel_task_top1_same_scene" in summary["final"]
    groups, _ = generated_groups(tmp_path / "pre" / "pretrain_memory", cfg.model, 4, 0)
    for g in groups:  # labels are the generator's: useful = same scene and saw a target
        assert all((s == 1.0) == (g.ref_scenes[i] == g.scene_id and g.seen_target[i]) for i, s in enumerate(g.srs))

    def layouts(path):
        return {
            json.dumps([json.loads(t.spec)[k] for k in ("doors", "objects")]) for t in schemas.read_records("tasks", path, Task)
        }

    bench = layouts(small_memory / "tasks" / "train.parquet") | layouts(small_memory / "tasks" / "test.parquet")
    assert not layouts(tmp_path / "pre" / "pretrain_memory" / "tasks" / "train.parquet") & bench  # disjoint scenes
    # fine-tune from it: epoch 0 (untrained by BT) already has the pretrained weights
    init = pretrained_scorer(tmp_path / "pre")
    fine = _train_cfg(
        small_memory,
        collected,
        tmp_path / "ft",
        model={"init_from": str(init), "local": tiny},
        distributed={"in_process_below": 10_000},  # init_from is read by the loop that both paths run
    )
    s = train_retriever(fine)
    from mart_dist.retrieval.scorer import read_meta

    assert read_meta(tmp_path / "ft" / "scorer")["base_model"] == read_meta(init)["base_model"]  # the pretrained tokenizer
    pre_model, _, _ = load_scorer(init)
    ft_model, _, _ = load_scorer(tmp_path / "ft" / "scorer")
    pre_w = dict(pre_model.backbone.named_parameters())
    moved = [
        n
        for n, p in ft_model.backbone.get_base_model().named_parameters()
        if "lora" not in n and n in pre_w and not torch.equal(p, pre_w[n])
    ]
    assert not moved  # LoRA adapts the pretrained backbone, which stays as pretrained
    assert s["final"]["epoch"] == 1 and bench


def test_a_lost_node_restarts_training_from_its_checkpoint(ray_local, small_memory, collected, tmp_path):
    """2 Ray Train workers on a 2-node cluster; the worker node is lost after a checkpoint and
    another joins: the group restarts from that checkpoint (every rank's RNG included) and ends
    where an uninterrupted training ends, with each epoch once in MLflow."""
    import mlflow
    from node_loss import run_drill

    over = {"model": {"lora": {"dropout": 0.1}}, "optim": {"epochs": 3}}
    # the uninterrupted reference in the driver: bit-equal to the worker group's (the test above)
    clean = train_retriever(
        _train_cfg(small_memory, collected, tmp_path / "clean", distributed={"in_process_below": 10_000}, **over)
    )
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = _train_cfg(
        small_memory,
        collected,
        tmp_path / "retriever",
        **over,
        distributed={"num_workers": 2, "cpus_per_worker": 1.0, "max_failures": 2},
        mlflow={"enabled": True, "tracking_uri": uri, "experiment": "r"},
    )
    # Ray Train writes its snapshot once a reported checkpoint is registered: resumable from then on
    trigger = "ray_train/train/checkpoint_manager_snapshot.json+0.3"
    drill = run_drill("train-retriever", cfg.model_dump(mode="json"), trigger, tmp_path, True)
    s = json.loads((tmp_path / "retriever" / "summary.json").read_text())
    assert any("RayTrainWorker" in name for name in drill["lost"]) and len(s["resumed_from_epochs"]) == 1  # the restart
    assert s["resumed_from_epochs"][0] in (1, 2)  # from a checkpoint, not from scratch
    assert s["final"]["epoch"] == 3 and s["final"]["step"] == clean["final"]["step"]
    for k in ("train_loss", "val_bt_loss", "val_pair_acc", "val_decisive_acc"):
        assert s["final"][k] == pytest.approx(clean["final"][k], rel=1e-5, abs=1e-6), k
    client = mlflow.MlflowClient(uri)
    run_id = (tmp_path / "retriever" / "mlflow_run_id.txt").read_text()
    assert [m.step for m in client.get_metric_history(run_id, "val_bt_loss")] == [0, 1, 2, 3]  # no step twice
    assert [m.step for m in client.get_metric_history(run_id, "train_loss")] == [1, 2, 3]


def test_a_stage1_prior_needs_its_encoder_and_no_none_item(small_memory, collected, tmp_path):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="stage1_prior needs scene_encoder"):
        _train_cfg(small_memory, collected, tmp_path, model={"stage1_prior": True, "no_reference_item": False})
    with pytest.raises(ValidationError, match="set model.no_reference_item: false"):
        _train_cfg(small_memory, collected, tmp_path, model={"stage1_prior": True}, scene_encoder=str(tmp_path))


def _interaction_cfg(tmp_path, encoder, **over):
    from mart_dist.config import PretrainConfig

    base = {
        "output_dir": str(tmp_path / "pre"),
        "labels": "interaction",
        "scene_encoder": str(encoder),
        "cache_dir": str(tmp_path / "cache"),
        "benchmark": {"seed": 1000003, "train_scenes": 3, "test_scenes": 1, "tasks_per_scene": 3},
        "collect": {"plan": {"references_per_task": 3, "random_references": 1, "repeats": 2, "strategy": "stage1"}},
        "model": {
            "template": "fused",
            "use_images": False,
            "lora": {"enabled": False},
            "stage1_prior": True,
            "no_reference_item": False,
            "local": {"hidden": 32, "intermediate": 64, "layers": 1},
        },
        "optim": {"epochs": 2, "tasks_per_batch": 2, "val_fraction": 0.34, "select": "val_novel_task_top1_same_scene"},
        "distributed": {"num_workers": 2, "cpus_per_worker": 0.5},
        "ray": {"num_actors": 2, "actor_num_cpus": 0.5},
        "mlflow": {"enabled": False},
    }
    for k, v in over.items():
        base[k] = {**base.get(k, {}), **v} if isinstance(v, dict) else v
    return PretrainConfig.model_validate(base)


def test_pretraining_on_interaction_with_generated_homes_is_cached_and_keeps_the_best_epoch(
    ray_local, small_memory, tmp_path, monkeypatch
):
    """labels interaction: the generated homes' stage-1 candidates are rolled out and their measured
    SRs train the scorer; the rollouts are cached by config (a second call runs nothing, another
    plan is another folder); optim.select keeps the epoch best on the whole-memory metric."""
    from conftest import untrained_scene_encoder

    from mart_dist.jobs import pretrain
    from mart_dist.retrieval.scorer import prior_meta, read_meta
    from mart_dist.train.loop import SELECTED_FILE

    cfg = _interaction_cfg(tmp_path, untrained_scene_encoder(tmp_path / "encoder"))
    summary = pretrain.pretrain_retriever(cfg)
    folder = pretrain.interaction_data(cfg)
    rows = schemas.read_table("sr", folder / "collect" / "sr.parquet").to_pylist()
    srs = {(r["task_id"], r["reference_id"]): r["sr"] for r in rows}
    pairs = schemas.read_table("pairs", folder / "collect" / "pairs.parquet").to_pylist()
    assert pairs and all(srs[(p["task_id"], p["chosen_id"])] > srs[(p["task_id"], p["rejected_id"])] for p in pairs)
    tasks = {t.task_id for t in schemas.read_records("tasks", folder / "tasks" / "train.parquet", Task)}
    assert {t for t, _ in srs} <= tasks  # the labels are the generated homes' own rollouts
    # the kept scorer is the best epoch's on the selection metric (ties: the earlier epoch)
    curve = dict(summary["history"]["val_novel_task_top1_same_scene"])
    best = max(curve, key=lambda e: (curve[e], -e))
    scorer = pretrain.pretrained_scorer(tmp_path / "pre")
    assert summary["selected"]["epoch"] == best == json.loads((scorer / SELECTED_FILE).read_text())["epoch"]
    assert prior_meta(scorer)["weight"] == pytest.approx(dict(summary["history"]["prior_weight"])[best])

    def refuse(*a, **k):
        raise AssertionError("the cached interaction was rebuilt")

    monkeypatch.setattr("mart_dist.jobs.build_memory.build_memory", refuse)
    monkeypatch.setattr("mart_dist.jobs.collect.collect_preferences", refuse)
    monkeypatch.setattr("mart_dist.jobs.train.train_retriever", refuse)
    assert pretrain.interaction_data(cfg) == folder  # the same config: found in the cache
    again = pretrain.pretrain_retriever(cfg.model_copy(update={"output_dir": tmp_path / "pre2"}))  # and its scorer
    assert again["selected"] == summary["selected"] and (pretrain.pretrained_scorer(tmp_path / "pre2") / "scorer.json").exists()
    shutil.rmtree(tmp_path / "cache")  # the run's copy stands alone: its base model came with it
    for run in ("pre", "pre2"):
        assert Path(read_meta(pretrain.pretrained_scorer(tmp_path / run))["base_model"]).is_relative_to(tmp_path / run)
    other = _interaction_cfg(tmp_path, tmp_path / "encoder", collect={"plan": {"repeats": 3}})
    assert pretrain.interaction_identity(other) != pretrain.interaction_identity(cfg)


def test_interaction_settings_are_checked_before_anything_runs(tmp_path):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="labels interaction: the candidates are stage 1's"):
        _interaction_cfg(tmp_path, tmp_path, scene_encoder=None)
    with pytest.raises(ValidationError, match="set by the pretraining"):
        _interaction_cfg(tmp_path, tmp_path, collect={"memory_dir": "x"})
    with pytest.raises(ValidationError, match="collect: invalid"):
        _interaction_cfg(tmp_path, tmp_path, collect={"plan": {"repeats": 0}})
    with pytest.raises(ValidationError, match="only apply with labels: interaction"):
        _interaction_cfg(tmp_path, tmp_path, labels="generated", model={"stage1_prior": False})


def test_the_best_epoch_ignores_nan_and_keeps_the_earlier_of_a_tie():
    from mart_dist.train.loop import best_epoch

    history = [{"epoch": 0, "m": 0.5}, {"epoch": 1, "m": float("nan")}, {"epoch": 2, "m": 0.7}, {"epoch": 3, "m": 0.7}]
    assert best_epoch(history, "m") == 2
    assert best_epoch(history[:2], "m") == 0
    assert best_epoch([{"epoch": 0, "m": float("nan")}], "m") is None


def test_training_with_the_scene_encoder_eye_learns_its_projector_on_two_workers(ray_local, small_memory, collected, tmp_path):
    """model.eye scene_encoder through Ray Train (2 DDP workers): the eye's projector trains, and the
    saved scorer holds it with its own copy of stage 1's encoder."""
    from conftest import untrained_scene_encoder
    from safetensors.torch import load_file

    from mart_dist.retrieval.eye import PROJECTOR_FILE
    from mart_dist.retrieval.scorer import ENCODER_DIR

    encoder = untrained_scene_encoder(tmp_path / "encoder")
    over = {"model": {"eye": "scene_encoder"}, "optim": {"warmup_ratio": 0.0}, "scene_encoder": str(encoder)}
    cfg = _train_cfg(small_memory, collected, tmp_path / "eye", **over)
    summary = train_retriever(cfg)
    scorer_dir = tmp_path / "eye" / "scorer"
    assert summary["final"]["epoch"] == 1 and (scorer_dir / ENCODER_DIR / "scene_encoder.safetensors").exists()
    trained = load_file(scorer_dir / PROJECTOR_FILE)
    model, _, _ = load_scorer(scorer_dir)
    torch.manual_seed(cfg.optim.seed)  # the projector's initialisation, as training drew it
    fresh, _ = build_scorer(summary["base_model"], cfg.model, encoder)
    assert any(not torch.equal(trained[k], v) for k, v in fresh.eye.projector.state_dict().items())
    assert all(torch.equal(trained[k], v) for k, v in model.eye.projector.state_dict().items())


def test_a_portable_scorer_resolves_its_folders_wherever_its_run_is_and_names_a_missing_one(tmp_path):
    import shutil

    from mart_dist.errors import InputError
    from mart_dist.retrieval.scorer import make_portable, read_meta

    run = tmp_path / "run"
    (run / "base_model").mkdir(parents=True)
    (run / "pre" / "scorer").mkdir(parents=True)
    model = {"init_from": str(run / "pre" / "scorer"), "warm_start": None}
    scorer = run / "retriever" / "scorer"
    scorer.mkdir(parents=True)
    (scorer / "scorer.json").write_text(json.dumps({"base_model": str(run / "base_model"), "model": model}))
    make_portable(scorer)
    moved = tmp_path / "elsewhere" / "run"
    shutil.move(str(run), str(moved))
    meta = read_meta(moved / "retriever" / "scorer")
    assert meta["base_model"] == str(moved / "base_model") and meta["model"]["init_from"] == str(moved / "pre" / "scorer")
    assert meta["model"]["warm_start"] is None
    shutil.rmtree(moved / "base_model")
    with pytest.raises(InputError, match="base_model '../../base_model'"):
        read_meta(moved / "retriever" / "scorer")
    hub = tmp_path / "hub"
    hub.mkdir()
    (hub / "scorer.json").write_text(json.dumps({"base_model": "llava-hf/llava-v1.6-mistral-7b-hf", "model": model}))
    make_portable(hub)  # a hub id is not a folder: kept as it is
    assert read_meta(hub)["base_model"] == "llava-hf/llava-v1.6-mistral-7b-hf"
