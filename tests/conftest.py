import os

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray for the whole session (starting Ray costs ~5 s)."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def smoke_benchmark():
    from mart_dist.config import BenchmarkConfig
    from mart_dist.envs.babyai_benchmark import generate_benchmark

    return generate_benchmark(BenchmarkConfig(train_scenes=4, test_scenes=3, tasks_per_scene=3))
