"""MLflow runs: one way to make them, and secret keys dropped by name, not by substring."""

from __future__ import annotations

from mart_dist.config import CollectConfig, MlflowConfig
from mart_dist.tracking import create_run, flatten, is_secret, mlflow_run, tracking_uri


def test_secret_filter_matches_key_names_not_substrings():
    assert not any(map(is_secret, ["mllm.max_tokens", "mllm.tokens_per_image", "mllm.api_key_env", "plan.seed"]))
    assert all(map(is_secret, ["api_key", "mllm.api_key", "hf_token", "s3.secret", "db.password", "openai_api_key"]))


def test_max_tokens_is_logged_and_an_api_key_is_not(tmp_path):
    import mlflow

    params = CollectConfig(memory_dir="m", output_dir="o").model_dump(mode="json")
    params["mllm"]["api_key"] = "sk-should-never-be-logged"  # as if a config had carried one
    cfg = MlflowConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", experiment="t")
    with mlflow_run(cfg, tmp_path, params, "collect") as run:
        run_id = run.info.run_id
    logged = mlflow.MlflowClient(cfg.tracking_uri).get_run(run_id).data.params
    assert logged["mllm.max_tokens"] == "512" and logged["mllm.tokens_per_image"] == "255"
    assert "mllm.api_key" not in logged and "sk-should-never-be-logged" not in str(logged)
    assert logged == flatten(params)


def test_a_rerun_reopens_the_run_its_file_names(tmp_path):
    cfg = MlflowConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", experiment="t")
    first = create_run(cfg, tmp_path, {"a": 1}, "train", resume_file=tmp_path / "run_id.txt")
    again = create_run(cfg, tmp_path, {"a": 1}, "train", resume_file=tmp_path / "run_id.txt")
    assert first == again and (tmp_path / "run_id.txt").read_text() == first.run_id
    assert create_run(MlflowConfig(enabled=False), tmp_path, {}, "x") is None


def test_runs_in_a_context_nest_under_the_parent_and_carry_its_tags(tmp_path):
    import mlflow

    from mart_dist.tracking import EXPERIMENT_KIND, run_context

    cfg = MlflowConfig(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", experiment="t")
    parent = create_run(cfg, tmp_path, {}, "pipeline")
    with run_context(parent, tags={"mart.overrides": "plan.repeats=2"}):
        child = create_run(cfg, tmp_path, {}, "collect")
    outside = create_run(cfg, tmp_path, {}, "alone")
    client = mlflow.MlflowClient(cfg.tracking_uri)
    tags = client.get_run(child.run_id).data.tags
    assert tags["mlflow.parentRunId"] == parent.run_id and tags["mart.overrides"] == "plan.repeats=2"
    assert "mlflow.parentRunId" not in client.get_run(outside.run_id).data.tags
    assert client.get_experiment_by_name("t").tags[EXPERIMENT_KIND[0]] == EXPERIMENT_KIND[1]


def test_a_relative_store_is_made_absolute_for_workers_in_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    uri = lambda given: tracking_uri(MlflowConfig(tracking_uri=given), tmp_path / "run")  # noqa: E731
    assert uri("sqlite:///runs/p/mlflow.db") == f"sqlite:///{tmp_path}/runs/p/mlflow.db"
    assert uri(f"sqlite:///{tmp_path}/a.db") == f"sqlite:///{tmp_path}/a.db"
    assert uri("mlruns") == (tmp_path / "mlruns").as_uri()
    assert uri("http://mlflow:5000") == "http://mlflow:5000"
    assert uri(None) == f"sqlite:///{tmp_path}/run/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///shared/m.db")
    assert uri(None) == f"sqlite:///{tmp_path}/shared/m.db"
