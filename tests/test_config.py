import subprocess
import sys

import pytest

from mart_dist.cli import main
from mart_dist.config import BuildMemoryConfig, ConfigError, load_config


def _write(tmp_path, text):
    p = tmp_path / "job.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, field, value",
    [
        ("output_dir: out\nbenchmark:\n  sead: 3\n", "benchmark.sead", "3"),
        ("output_dir: out\nbenchmark:\n  train_scenes: many\n", "benchmark.train_scenes", "'many'"),
        ("output_dir: out\nbenchmark:\n  room_size: 2\n", "benchmark.room_size", "2"),
        ("output_dir: out\nray:\n  actor_num_cpus: -1\n", "ray.actor_num_cpus", "-1"),
        ("benchmark: {}\n", "output_dir", "<missing>"),
        ("output_dir: out\nbenchmark:\n  first_observation: fisheye\n", "benchmark.first_observation", "'fisheye'"),
    ],
)
def test_bad_field_names_file_field_and_value(tmp_path, text, field, value):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(path, BuildMemoryConfig)
    msg = str(e.value)
    assert str(path) in msg and f"'{field}'" in msg and f"(value: {value})" in msg


def test_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(_write(tmp_path, "output_dir: [unclosed\n"), BuildMemoryConfig)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml", BuildMemoryConfig)
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(_write(tmp_path, "- a\n- b\n"), BuildMemoryConfig)


def test_valid_config_is_typed(tmp_path):
    cfg = load_config(_write(tmp_path, f"output_dir: {tmp_path}/o\nbenchmark:\n  seed: 7\n"), BuildMemoryConfig)
    assert cfg.benchmark.seed == 7 and cfg.ray.num_cpus == 2 and cfg.output_dir.name == "o"


def test_cli_exits_nonzero_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    path = _write(tmp_path, f"output_dir: {out}\nbenchmark:\n  tasks_per_scene: 0\n")
    assert main(["build-memory", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "benchmark.tasks_per_scene" in err and str(path) in err
    assert not out.exists()


def test_job_entry_point_exit_code(tmp_path):
    path = _write(tmp_path, "output_dir: x\nunknown_key: 1\n")
    r = subprocess.run([sys.executable, "-m", "mart_dist", "build-memory", "--config", str(path)], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown_key" in r.stderr


def test_every_shipped_config_is_valid():
    """Each jobs/*.yaml validates against its job's config class (the 7B one included)."""
    from pathlib import Path

    from mart_dist.cli import JOBS
    from mart_dist.envs.ai2thor.tasks import load_tasks
    from mart_dist.jobs.pipeline import PipelineConfig

    by_prefix = {name.replace("-", "_"): job.config for name, job in JOBS.items()} | {"pipeline": PipelineConfig}
    files = sorted(Path("jobs").glob("*.yaml"))
    assert len(files) >= 5
    for f in files:
        if f.stem == "ai2thor_tasks":  # a task file, not a job config
            assert load_tasks(f)
            continue
        cls = next(c for prefix, c in by_prefix.items() if f.stem.startswith(prefix))
        load_config(f, cls)


def test_overrides_are_typed_and_validated_like_the_file(tmp_path):
    from mart_dist.config import CollectConfig

    path = tmp_path / "c.yaml"
    path.write_text("memory_dir: m\noutput_dir: o\nplan: {repeats: 4}\n")
    cfg = load_config(path, CollectConfig, ["plan.repeats=2", "ray.address=null", "mllm.model=gpt-x", "faults.max_attempts=5"])
    assert cfg.plan.repeats == 2 and cfg.ray.address is None and cfg.mllm.model == "gpt-x" and cfg.faults.max_attempts == 5
    with pytest.raises(ConfigError, match=r"with plan.repetas=2: invalid config\n  field 'plan.repetas': Extra inputs"):
        load_config(path, CollectConfig, ["plan.repetas=2"])
    with pytest.raises(ConfigError, match=r"field 'plan.repeats': .* \(value: 'many'\)"):
        load_config(path, CollectConfig, ["plan.repeats=many"])
    with pytest.raises(ConfigError, match="override 'plan.repeats' is not key=value"):
        load_config(path, CollectConfig, ["plan.repeats"])
    with pytest.raises(ConfigError, match="'plan.repeats' is a value, not a section"):
        load_config(path, CollectConfig, ["plan.repeats.x=1"])


def test_pipeline_overrides_reach_the_stage_configs():
    from mart_dist.jobs.pipeline import PipelineConfig, stage_configs

    cfg = load_config("jobs/pipeline_smoke.yaml", PipelineConfig, ["collect.plan.repeats=3", "train.optim.epochs=2"])
    stages = stage_configs(cfg)
    assert stages["collect"].plan.repeats == 3 and stages["train"].optim.epochs == 2
    with pytest.raises(ConfigError, match=r"section 'collect':\n  field 'plan.repeatz'"):
        load_config("jobs/pipeline_smoke.yaml", PipelineConfig, ["collect.plan.repeatz=3"])
