"""The main job end to end: `mart pipeline --preset smoke` in a fresh process, then a rerun that skips,
and the same pipeline killed at 8 points over every stage."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from mart_dist.config import ConfigError, load_config
from mart_dist.jobs.pipeline import PipelineConfig


def _run(args, cwd):
    # mlflow.set_tracking_uri() in earlier tests exports MLFLOW_TRACKING_URI; the job must use its own store
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    return subprocess.run(
        [sys.executable, "-m", "mart_dist", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


REPO = Path(__file__).resolve().parents[1]


def _smoke_config(tmp_path: Path, **more) -> Path:
    cfg = yaml.safe_load((REPO / "jobs" / "pipeline_smoke.yaml").read_text())
    cfg.update(output_dir=str(tmp_path / "run"), **more)
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One uninterrupted `mart pipeline --preset smoke` (with a storage URI): (its folder, config, process)."""
    tmp_path = tmp_path_factory.mktemp("smoke")
    path = _smoke_config(tmp_path, storage_uri=(tmp_path / "store").as_uri())  # durable storage through pyarrow
    return tmp_path, path, _run(["pipeline", "--config", str(path)], REPO)


@pytest.mark.slow
def test_smoke_pipeline_runs_every_stage_then_skips_them(smoke):
    tmp_path, path, first = smoke
    repo = REPO
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.count("| SR ↑ |") == 2 and "mart ui --root" in first.stdout and "stage times:" in first.stdout
    # quiet by default: Ray's and MLflow's lines are in the run's log, not on the console
    log = (tmp_path / "run" / "logs" / "pipeline.log").read_text()
    for line in ("Started a local Ray instance", "mlflow.pyfunc: Validating input example"):
        assert line not in first.stdout + first.stderr and line in log
    results = json.loads((tmp_path / "run" / "evaluation" / "results.json").read_text())
    assert set(results) == {"with_own", "novel_task", "differences", "retrieval"}
    ranked = {"LP", "SL", "RAP", "Scene encoder", "Scene encoder + RAP", "MART", "MART one-stage", "MART+Abstain", "Sim+FTM"}
    for protocol in ("with_own", "novel_task"):
        assert ranked | {"PA", "Oracle", "MART w/o Abstraction"} == set(results[protocol])
        assert all(r["n_episodes"] > 0 for r in results[protocol].values())
        assert set(results["retrieval"][protocol]) == ranked  # the ranking methods' retrieval quality
        assert all(0 <= q["top1_same_scene"] <= q["recall_at_8"] <= 1 for q in results["retrieval"][protocol].values())
        assert "MART-Scene encoder" in results["differences"][protocol]
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'run' / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("mart-dist").experiment_id])
    names = {r.info.run_name for r in runs}
    assert any(n.startswith("collect") for n in names) and any(n.startswith("train") for n in names)
    evaluation = next(r for r in runs if r.info.run_name.startswith("evaluate"))
    assert "novel_task.MART.sr" in evaluation.data.metrics and "with_own.Sim_FTM.sr" in evaluation.data.metrics
    assert "novel_task.MART-RAP.diff" in evaluation.data.metrics
    assert {"results.md", "figure2.png", "sr_by_method.png"} <= {a.path for a in client.list_artifacts(evaluation.info.run_id)}
    (parent,) = [r for r in runs if r.info.run_name.startswith("pipeline")]  # one run per pipeline, the stages nested
    assert all(r.data.tags.get("mlflow.parentRunId") == parent.info.run_id for r in runs if r is not parent)
    assert {"stage_seconds.memory", "stage_seconds.evaluate"} <= set(parent.data.metrics)
    # where each stage's time went (mart_dist.profiling), in its marker and on the pipeline's run
    phases = {s: json.loads((tmp_path / "run" / "stages" / f"{s}.json").read_text())["phases"] for s in ("evaluate", "train")}
    assert {"probe", "probe/actor start-up", "probe/rollouts", "retrieval", "method rollouts"} <= set(phases["evaluate"])
    # the ranking actors' seconds by retriever (side by side, so their sum may pass the phase's wall time)
    by_retriever = {p: v for p, v in phases["evaluate"].items() if p.startswith("retrieval/actors: ")}
    assert "retrieval/actors: actor start-up" in by_retriever and all(v > 0 for v in by_retriever.values())
    assert {p.removeprefix("retrieval/actors: ") for p in by_retriever} > {"RAP", "Oracle"}
    # the smoke's training is small: every rank in the driver (distributed.in_process_below)
    assert 0 < phases["train"]["in-process fit/training steps"] < phases["train"]["in-process fit"]
    logged = {"phase_seconds.evaluate.retrieval", "phase_seconds.evaluate.retrieval/actors__MART_Abstain"}
    assert logged <= set(parent.data.metrics)  # MLflow's names: the phase's "+", ":" and " " become "_"
    parent_artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {
        "results_table.json",
        "results.md",
        "sr_by_method.png",
        "learning_curve.png",
        "pretraining_curves.png",
    } <= parent_artifacts
    (encoder,) = [r for r in runs if r.info.run_name == "pretrain-scene-encoder"]  # cached or trained: one run, its curves
    assert "heldout.top1_same_scene" in encoder.data.metrics and "current.top1_same_scene" in encoder.data.metrics
    store = tmp_path / "store"
    assert json.loads((store / "evaluation" / "results.json").read_text()) == results
    assert list((store / "retriever" / "ray_train" / "in_process").glob("checkpoint_*")), "checkpoints go to the storage URI"
    import shutil

    shutil.rmtree(tmp_path / "run")  # a new head node: nothing local
    again = _run(["pipeline", "--config", str(path)], repo)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (
        "restoring" in again.stdout and again.stdout.count("complete for this config, skipped") == 7
    )  # incl. encoder, index and round1
    assert json.loads((tmp_path / "run" / "evaluation" / "results.json").read_text()) == results


# (where, a path under output_dir whose first appearance in a run triggers the kill, then seconds)
KILL_POINTS = [
    ("build-memory, the planner's episodes running", "expert/train/plan.json", 0.3),
    ("collection, episodes running", "collect/plan.json", 0.5),
    ("training, after its first checkpoint", "retriever/ray_train/in_process/checkpoint_*", 0.3),
    ("round 1, its collection", "collect_round1/plan.json", 0.5),
    ("round 1, its training's first checkpoint", "retriever_round1/ray_train/in_process/checkpoint_*", 0.0),
    ("evaluation, retrieval", "evaluation/probe/sr.parquet", 1.0),
    ("evaluation, the method rollouts", "evaluation/rollouts/plan.json", 0.3),
    ("evaluation, writing the results", "evaluation/figure2.png", 0.0),
]


def _kill_at(path: Path, out: Path, pattern: str, delay: float) -> dict:
    """Run the pipeline; when ``pattern`` first matches a new path under ``out``, SIGKILL its process group."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    before = set(out.glob(pattern))
    started = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mart_dist", "pipeline", "--config", str(path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the driver and the Ray it started
    )
    while proc.poll() is None and not set(out.glob(pattern)) - before:
        time.sleep(0.05)
    time.sleep(delay)
    running = sorted(p.name.removesuffix(".started.json") for p in (out / "stages").glob("*.started.json"))
    inside = [s for s in running if not (out / "stages" / f"{s}.json").exists()]
    killed = proc.poll() is None
    if killed:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return {"killed": killed, "stage": inside[0] if inside else "-", "after_s": round(time.monotonic() - started, 1)}


@pytest.mark.slow
def test_the_driver_killed_anywhere_reruns_to_the_same_results(smoke, tmp_path):
    """SIGKILL of the pipeline's process group at 8 points over every stage, a rerun after
    each: the final results.json equals the uninterrupted run's, and no table holds an episode twice."""
    from mart_dist.rollout.pool import existing_episodes

    reference = json.loads((smoke[0] / "run" / "evaluation" / "results.json").read_text())
    path, out = _smoke_config(tmp_path), tmp_path / "run"
    report = [{"where": where, **_kill_at(path, out, pattern, delay)} for where, pattern, delay in KILL_POINTS]
    (tmp_path / "kill_points.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    assert all(r["killed"] for r in report), report
    final = _run(["pipeline", "--config", str(path)], REPO)
    assert final.returncode == 0, final.stderr[-3000:]
    assert json.loads((out / "evaluation" / "results.json").read_text()) == reference
    for table in ("collect", "collect_round1", "evaluation/probe", "evaluation/rollouts"):
        ids = [r.episode_id for r in existing_episodes(out / table / "episodes")]
        assert len(ids) == len(set(ids)), table


@pytest.mark.slow
def test_a_moved_run_folder_evaluates_to_the_same_results(smoke, tmp_path):
    """The smoke run copied elsewhere and the original hidden (renamed) while ``mart evaluate``
    runs on the copy, with its config's paths moved: the same ``results.json``."""
    import shutil

    root = smoke[0] / "run"
    reference = json.loads((root / "evaluation" / "results.json").read_text())
    moved, hidden = tmp_path / "elsewhere" / "run", root.with_name("run.hidden")
    shutil.copytree(root, moved)
    stage = json.loads((moved / "stages" / "evaluate.json").read_text())["config"]
    cfg = json.loads(json.dumps(stage).replace(str(root), str(moved)))
    cfg.update(output_dir=str(moved / "evaluation_moved"), mlflow={"enabled": False})
    path = tmp_path / "evaluate.yaml"
    path.write_text(yaml.safe_dump(cfg))
    root.rename(hidden)  # nothing may reach the original
    try:
        done = _run(["evaluate", "--config", str(path)], tmp_path)
    finally:
        hidden.rename(root)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((moved / "evaluation_moved" / "results.json").read_text()) == reference


@pytest.mark.slow
def test_the_registered_scorer_evaluates_to_the_same_results(smoke, tmp_path):
    """The pipeline registered its evaluated scorer (one version, linked from its run): ``mart
    evaluate`` with ``scorer_dir: models:/mart-scorer/1`` gives the run's ``results.json``."""
    from mlflow import MlflowClient

    root = smoke[0] / "run"
    client = MlflowClient(f"sqlite:///{root / 'mlflow.db'}")
    [version] = client.search_model_versions("name='mart-scorer'")
    parent = client.get_run((root / "mlflow_run_id.txt").read_text().strip())
    assert parent.data.tags["mart.registered_model"] == "models:/mart-scorer/1" == f"models:/mart-scorer/{version.version}"
    assert "#/models/mart-scorer/versions/1" in parent.data.tags["mlflow.note.content"]
    assert client.get_run(version.run_id).info.run_name.startswith("train-")  # logged by the run that trained it
    cfg = json.loads((root / "stages" / "evaluate.json").read_text())["config"]
    cfg.update(scorer_dir="models:/mart-scorer/1", output_dir=str(root / "evaluation_registered"), mlflow={"enabled": False})
    path = tmp_path / "evaluate.yaml"
    path.write_text(yaml.safe_dump(cfg))
    done = _run(["evaluate", "--config", str(path)], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    reference = json.loads((root / "evaluation" / "results.json").read_text())
    assert json.loads((root / "evaluation_registered" / "results.json").read_text()) == reference


def test_phases_nest_under_the_open_one_and_are_taken_once():
    import time

    from mart_dist import profiling

    profiling.take()
    with profiling.phase("probe"):
        with profiling.phase("rollouts"):
            time.sleep(0.02)
        profiling.add("actor start-up", 1.5)
    with profiling.phase("probe"):  # a phase opened again sums
        pass
    profiling.add("training steps", 2.0)
    got = profiling.take()
    assert set(got) == {"probe", "probe/rollouts", "probe/actor start-up", "training steps"}
    assert got["probe"] >= got["probe/rollouts"] >= 0.02 and got["probe/actor start-up"] == 1.5
    assert profiling.take() == {}


def test_pipeline_config_errors_name_the_section_and_field(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("collect:\n  plan: {repeats: 0}\n")
    try:
        load_config(path, PipelineConfig)
    except ConfigError as e:
        assert "section 'collect'" in str(e) and "plan.repeats" in str(e) and str(path) in str(e)
    else:
        raise AssertionError("no error")
    path.write_text("train:\n  collect_dir: elsewhere\n")
    try:
        load_config(path, PipelineConfig)
    except ConfigError as e:
        assert "derive from output_dir" in str(e)
    else:
        raise AssertionError("no error")


def test_fresh_refuses_a_folder_the_pipeline_did_not_make(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    cfg = tmp_path / "p.yaml"
    cfg.write_text(f"output_dir: {tmp_path}\n")
    out = _run(["pipeline", "--config", str(cfg), "--fresh"], tmp_path)
    assert out.returncode == 2 and "refusing to delete" in out.stderr
    assert (tmp_path / "precious.txt").exists()


def test_a_stage_reruns_when_anything_upstream_changed(tmp_path, monkeypatch):
    """The stage runners are replaced by recorders (the orchestration is under test, not the stages):
    a new benchmark seed must rerun collect, train and evaluate and remove their stale outputs."""
    from mart_dist.jobs import pipeline

    calls = []

    def recorder(stage):
        def run(cfg):
            calls.append(stage)
            name = pipeline.STAGES[stage][1][-1]
            target = tmp_path / "run" / name
            target.mkdir(parents=True, exist_ok=True)
            (target / "written_by.json").write_text(json.dumps(cfg.model_dump(mode="json"), default=str))
            if stage == "evaluate":
                (target / "results.json").write_text("{}")
            return {}

        return run

    monkeypatch.setattr(pipeline, "RUNNERS", {s: recorder(s) for s in pipeline.STAGES})

    def cfg(seed, repeats=2):
        return PipelineConfig.model_validate(
            {
                "output_dir": str(tmp_path / "run"),
                "build_memory": {"benchmark": {"seed": seed}},
                "evaluate": {"repeats": repeats},
            }
        )

    quiet = lambda _msg: None  # noqa: E731
    every = ["memory", "index", "collect", "train", "evaluate"]  # no pretrain section: that stage is off
    pipeline.run_pipeline(cfg(0), log=quiet)
    assert calls == ["memory", "encoder", *every[1:]]
    (tmp_path / "run" / "collect" / "old_pairs.parquet").write_text("stale")
    calls.clear()
    pipeline.run_pipeline(cfg(0), log=quiet)
    assert calls == []  # nothing changed: every stage skipped
    pipeline.run_pipeline(cfg(1), log=quiet)
    assert calls == every  # the seed feeds every stage below the memory, but not the encoder (its own config)
    assert not (tmp_path / "run" / "collect" / "old_pairs.parquet").exists()
    calls.clear()
    pipeline.run_pipeline(cfg(1, repeats=3), log=quiet)
    assert calls == ["evaluate"]  # a change at the bottom reruns only the bottom


def test_a_pretrain_section_adds_the_stage_and_fine_tunes_from_it(tmp_path):
    from mart_dist.jobs import pipeline

    cfg = PipelineConfig.model_validate(
        {"output_dir": str(tmp_path / "run"), "pretrain": {"optim": {"epochs": 1}}, "train": {"model": {"template": "fused"}}}
    )
    stages = pipeline.stage_configs(cfg)
    assert stages["pretrain"].output_dir == tmp_path / "run" and stages["pretrain"].optim.epochs == 1
    assert stages["train"].model.init_from == tmp_path / "run" / "pretrain_retriever" / "scorer"
    assert stages["train"].model.template == "fused"  # the section's own model settings are kept
    assert "pretrain" not in pipeline.stage_configs(PipelineConfig(output_dir=tmp_path / "run"))


def test_an_interaction_pretrain_section_takes_stage1_the_cache_and_the_collections_agent(tmp_path):
    from mart_dist.jobs import pipeline

    out = tmp_path / "run"
    cfg = PipelineConfig.model_validate(
        {
            "output_dir": str(out),
            "build_memory": {"benchmark": {"room_colours": False, "seed": 3}},
            "collect": {"plan": {"repeats": 3, "strategy": "stage1"}, "explorer": {"epsilon": 0.1}},
            "pretrain": {
                "labels": "interaction",
                "benchmark": {"train_scenes": 7},
                "collect": {"explorer": {"epsilon": 0.2}},
                "model": {"lora": {"enabled": False}, "stage1_prior": True, "no_reference_item": False},
            },
        }
    )
    graph = pipeline.stage_graph(cfg)
    pre = graph["pretrain"].config
    assert pre.scene_encoder == out / pipeline.ENCODER and pre.cache_dir == tmp_path / "interaction"
    assert "encoder" in graph["pretrain"].reads  # the candidates and the prior are stage 1's
    collect = pre.interaction_collect(tmp_path, None)
    assert collect.plan.repeats == 3 and collect.explorer.epsilon == 0.2  # the collection's plan, the section's override
    # the homes are the pretraining's own (seed, count), rendered as the benchmark's
    assert pre.benchmark.seed == 1_000_003 and pre.benchmark.train_scenes == 7 and not pre.benchmark.room_colours


def test_rounds_sit_between_training_and_evaluation_each_warm_from_the_last(tmp_path):
    from mart_dist.jobs import pipeline

    out = tmp_path / "run"
    stages = pipeline.stage_configs(PipelineConfig.model_validate({"output_dir": str(out), "rounds": 2, "round_epochs": 3}))
    assert list(stages) == ["memory", "encoder", "index", "collect", "train", "round1", "round2", "evaluate"]
    r1, r2 = stages["round1"], stages["round2"]
    assert r1.scorer_dir == out / "retriever" / "scorer" and r2.scorer_dir == out / "retriever_round1" / "scorer"
    assert r2.train.model.warm_start == r2.scorer_dir and r2.train.optim.epochs == 3
    assert r2.train.extra_collect_dirs == [out / "collect_round1", out / "collect_round2"]
    assert r2.collect.references_file == out / "collect_round2" / "references.json"
    stored = pipeline.stage_configs(
        PipelineConfig.model_validate({"output_dir": str(out), "rounds": 1, "storage_uri": "s3://b/p"})
    )
    assert stored["round1"].train.checkpoint_storage == "s3://b/p/retriever_round1/ray_train"  # not the first training's run
    assert stages["evaluate"].scorer_dir == out / "retriever_round2" / "scorer"
    graph = pipeline.stage_graph(PipelineConfig.model_validate({"output_dir": str(out), "rounds": 2}))
    assert [graph[s].reads for s in ("round1", "round2", "evaluate")] == [
        ("memory", "collect", "train"),
        ("memory", "collect", "round1"),
        ("memory", "round2", "encoder", "index"),
    ]
    assert graph["round2"].writes == ("collect_round2", "retriever_round2") and graph["round2"].job == "round"


@pytest.mark.slow
def test_the_results_page_holds_the_runs_numbers(smoke, tmp_path):
    """`mart report` on the smoke run: the page's summary row and each method's SR cell are the
    run's results.json, the command that made the run is cited, and the README's block takes the
    page's own table; a folder without results is an input error (exit 2)."""
    import re

    from mart_dist.methods import METHODS

    run = smoke[0] / "run"
    results = json.loads((run / "evaluation" / "results.json").read_text())
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- results:begin -->\nold\n<!-- results:end -->\nend\n")
    page = tmp_path / "docs" / "results.md"
    done = _run(["report", str(run), "--out", str(page), "--readme", str(readme)], REPO)
    assert done.returncode == 0, done.stderr
    text = page.read_text()
    assert f"mart pipeline --config {smoke[1]}" in text  # the run's own command, from pipeline.json
    assert (tmp_path / "docs" / "images" / "results_sr.png").stat().st_size > 10_000
    for protocol in ("novel_task", "with_own"):
        row = next(line for line in text.splitlines() if line.startswith("| ") and line.split(" | ")[0].endswith(f", {protocol}"))
        cells = row.split(" | ")
        for i, method in enumerate(("PA", "RAP", "Scene encoder", "MART", "Oracle")):
            assert float(cells[2 + i]) == pytest.approx(results[protocol][method]["sr"], abs=5e-4)
        d = results["differences"][protocol]["MART-Scene encoder"]
        assert cells[7].startswith(f"{d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]")
        section = text.split(f"### {protocol}")[1]
        sr_row = next(line for line in section.splitlines() if line.startswith("| SR ↑"))
        assert [float(c) for c in re.findall(r"\| (\d\.\d{3}) \[", sr_row)] == pytest.approx(
            [results[protocol][m]["sr"] for m in METHODS if m in results[protocol]], abs=5e-4
        )
    table = next(block for block in text.split("\n\n") if block.startswith("| run, protocol"))
    assert readme.read_text() == f"intro\n<!-- results:begin -->\n{table}\n<!-- results:end -->\nend\n"
    empty = _run(["report", str(tmp_path), "--out", str(page)], REPO)
    assert empty.returncode == 2 and "no results.json" in empty.stderr and "Traceback" not in empty.stderr


def test_the_readme_shows_the_results_page_table():
    """The front page's results table is the one `mart report` wrote into docs/results.md."""
    readme = (REPO / "README.md").read_text()
    block = readme.split("<!-- results:begin -->\n")[1].split("\n<!-- results:end -->")[0]
    assert block.startswith("| run, protocol |") and block in (REPO / "docs" / "results.md").read_text()
