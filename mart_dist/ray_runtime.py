"""Connecting to Ray: the cluster when an address is given (or RAY_ADDRESS is set, as under
``ray job submit``), otherwise a local Ray sized by the config."""

from __future__ import annotations

import os

import ray

from .config import RayConfig


def init_ray(cfg: RayConfig) -> None:
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = cfg.address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address)
    else:
        ray.init(num_cpus=cfg.num_cpus, include_dashboard=False)


def actor_count(cfg: RayConfig, n_items: int) -> int:
    return max(1, min(cfg.num_actors, n_items))


def actor_options(cfg: RayConfig) -> dict:
    """Resources of one simulator-holding actor (fractions let several share a CPU or GPU)."""
    return {"num_cpus": cfg.actor_num_cpus, "num_gpus": cfg.actor_num_gpus}
