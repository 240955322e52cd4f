"""The agent's local VLM backend (mllm.backend: local): HF generation with a tiny LLaVA / LLaVA-Next
built from configs in code (random init, a locally trained tokenizer, a plain chat template), the
same prompts as the API backend, on the real environment and the real rollout actors."""

import numpy as np
import pytest

from mart_dist import schemas
from mart_dist.agents.mllm import BudgetExhausted, make_client, user_message
from mart_dist.agents.mllm_policy import MllmPolicy, prompt
from mart_dist.config import BenchmarkConfig, CollectConfig, ConfigError, LocalModelConfig, MllmConfig, load_config
from mart_dist.envs import make_env
from mart_dist.episode import run_episode
from mart_dist.jobs.build_memory import env_kwargs
from mart_dist.jobs.collect import rollout_spec
from mart_dist.records import Task
from mart_dist.retrieval.local_model import build_local_model
from mart_dist.rollout.plan import PlannedEpisode, episode_id
from mart_dist.rollout.pool import RolloutPool

TEXTS = [prompt("planning"), prompt("reflection"), prompt("reference"), "action : moveahead reasoning"]


@pytest.fixture(scope="module", params=["llava", "llava_next"])
def tiny_vlm(request, tmp_path_factory):
    return build_local_model(tmp_path_factory.mktemp(request.param), TEXTS, LocalModelConfig(), request.param)


def _cfg(path, **kw):
    return MllmConfig(backend="local", model_path=path, max_tokens=6, **kw)


def test_local_client_formats_images_and_counts_tokens(tiny_vlm):
    client = make_client(_cfg(tiny_vlm, max_requests=3))
    image = np.full((32, 32, 3), 120, np.uint8)
    text_only = client.chat([user_message("Current task: go to the red ball.")])
    text_tokens = client.usage.prompt_tokens
    with_images = client.chat([user_message("Current task: go to the red ball.", [image, image])])
    assert isinstance(text_only, str) and isinstance(with_images, str)
    patches = (LocalModelConfig().image_size // LocalModelConfig().patch_size) ** 2
    assert client.usage.requests == 2 and client.usage.completion_tokens <= 2 * 6
    assert client.usage.prompt_tokens - 2 * text_tokens >= 2 * patches  # both images became image tokens
    client.chat([user_message("again")])
    with pytest.raises(BudgetExhausted, match="mllm.max_requests"):
        client.chat([user_message("one too many")])


def test_local_policy_runs_an_episode_and_is_deterministic(tiny_vlm, small_memory):
    task = schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)[0]
    env = make_env("babyai", **env_kwargs(BenchmarkConfig()))
    runs = []
    for _ in range(2):
        client = make_client(_cfg(tiny_vlm))
        runs.append(run_episode(env, MllmPolicy(client, env.action_templates()), task, 3, 3))
    assert runs[0].steps == 3 and runs[0].actions == runs[1].actions  # greedy decoding at temperature 0
    assert client.usage.requests == 3 + 2  # planning every step, reflection from step 2 on


def test_local_backend_on_rollout_actors(small_memory, tmp_path, ray_local):
    tiny_vlm = build_local_model(tmp_path / "vlm", TEXTS, LocalModelConfig(), "llava")
    task = schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)[0]
    cfg = CollectConfig.model_validate(
        {
            "memory_dir": str(small_memory),
            "output_dir": str(tmp_path / "out"),
            "split": "test",
            "policy": "mllm",
            "mllm": {"backend": "local", "model_path": str(tiny_vlm), "max_tokens": 6},
            "ray": {"num_actors": 1, "actor_num_cpus": 0.5},
            "mlflow": {"enabled": False},
            "episode": {"horizon_per_subtask": 2},
        }
    )
    plan = [PlannedEpisode(episode_id(task.task_id, None, 0, 5), task.task_id, None, 0, 5)]
    rows, _ = RolloutPool(rollout_spec(cfg)).run(plan, cfg.output_dir)
    assert rows[0].status == "failure" and rows[0].policy == "mllm"  # a random model fails; it is not infra
    assert rows[0].mllm.requests == 2 + 1 and rows[0].mllm.prompt_tokens > 0


def test_local_backend_errors_name_the_field(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("memory_dir: m\noutput_dir: o\npolicy: mllm\nmllm: {backend: local}\n")
    with pytest.raises(ConfigError, match="mllm.backend 'local' needs mllm.model_path"):
        load_config(path, CollectConfig)
    with pytest.raises(ValueError, match=r"mllm.model_path .*config.json missing"):
        make_client(_cfg(tmp_path))
