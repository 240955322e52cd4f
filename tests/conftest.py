import os
import tempfile

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
# the fusion tower's vectors (retrieval/fusion.py) go to a per-session folder, not the user's cache
os.environ.setdefault("MART_CACHE", tempfile.mkdtemp(prefix="mart-cache-"))


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray for the whole session (starting Ray costs ~5 s)."""
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def smoke_benchmark():
    from mart_dist.config import BenchmarkConfig
    from mart_dist.envs.babyai.benchmark import generate_benchmark

    return generate_benchmark(BenchmarkConfig(train_scenes=4, test_scenes=3, tasks_per_scene=3))


def build_small_memory(out, train_scenes: int, test_scenes: int, store_images: bool):
    """A memory of 3-task scenes built through the real job (on the session's Ray)."""
    from mart_dist.config import BenchmarkConfig, BuildMemoryConfig, RayConfig
    from mart_dist.jobs.build_memory import build_memory

    build_memory(
        BuildMemoryConfig(
            output_dir=out,
            benchmark=BenchmarkConfig(train_scenes=train_scenes, test_scenes=test_scenes, tasks_per_scene=3),
            ray=RayConfig(num_actors=2, actor_num_cpus=0.5),
            store_images=store_images,
        )
    )
    return out


@pytest.fixture(scope="session")
def small_memory(tmp_path_factory, ray_local):
    """A built memory (3 train scenes x 3 tasks, 2 test scenes x 3) without images."""
    return build_small_memory(tmp_path_factory.mktemp("memory"), 3, 2, store_images=False)


@pytest.fixture(scope="session")
def small_memory_images(tmp_path_factory, ray_local):
    """small_memory's benchmark with every observation's image (stage 1 reads them)."""
    return build_small_memory(tmp_path_factory.mktemp("memory_images"), 3, 2, store_images=True)


@pytest.fixture(scope="session")
def collected(small_memory, tmp_path_factory):
    """small_memory's collection: 4 references per task, 2 repeats (the scorers' training data)."""
    from mart_dist.config import CollectConfig
    from mart_dist.jobs.collect import collect_preferences

    out = tmp_path_factory.mktemp("collected") / "collect"
    cfg = {
        "memory_dir": str(small_memory),
        "output_dir": str(out),
        "mlflow": {"enabled": False},
        "plan": {"references_per_task": 4, "repeats": 2},
        "ray": {"num_actors": 2, "actor_num_cpus": 0.5},
    }
    collect_preferences(CollectConfig.model_validate(cfg))
    return out


def untrained_scene_encoder(path):
    """A stage-1 encoder with its initial weights (a real encoder, not trained: for plumbing tests)."""
    from mart_dist.retrieval.stage1.encoder import ViewEncoder, save_encoder

    save_encoder(ViewEncoder(), path, {"images": "all", "seed": 0, "tau": 0.05}, [])
    return path


def episode_record(task_id, reference_id, success, status=None, steps=0, subtask_successes=None, subtask_steps=None, repeat=0):
    """An episode record as the rollout service writes it (for the math tests)."""
    from mart_dist.records import EpisodeRecord, EpisodeStatus

    status = EpisodeStatus(status or ("success" if success else "failure"))
    subs = list(subtask_successes) if subtask_successes is not None else [bool(success)]
    return EpisodeRecord(
        f"{task_id}/{reference_id}/{repeat}/{id(subs)}",
        task_id,
        None,
        reference_id,
        repeat,
        0,
        status,
        bool(success),
        subs,
        steps,
        subtask_steps,
        [],
        [],
        None,
        None,
        "explorer",
        "babyai",
        1,
        None,
        0.0,
        "w",
    )


def pytest_collection_modifyitems(config, items):
    """Every test that starts Ray (the session's local Ray, hence every memory, collection,
    training or pipeline) is ``slow``; ``pytest -m "not slow"`` is the quick subset."""
    for item in items:
        if "ray_local" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
