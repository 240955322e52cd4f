"""What a rollout pool runs: the typed spec every job that rolls out episodes builds.

Build-memory (the expert planner), collection, the evaluation's probe and rollouts, the
reference-effect study and the benchmarks all describe their rollouts with a :class:`RolloutSpec`
and hand it to :class:`~mart_dist.rollout.pool.RolloutPool`; none of them builds another job's config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from ..config import AgentSettings, EpisodeConfig, FaultConfig, FaultInjection, PlannerConfig, RayConfig, _Strict


class RolloutSpec(_Strict):
    """The memory to roll out against, who acts, how episodes are shaped and contained, and where
    the actors run. The simulator backend and its settings come from the memory's manifest.

    ``form`` 'expert': the backend's expert planner acts, one episode per task, and each solved
    episode also yields its memory trajectory (build-memory; ``memory_dir`` is the memory being
    built, whose manifest and tasks are written first). 'agent': ``agent`` acts, against the memory."""

    memory_dir: Path
    split: Literal["train", "test"]
    form: Literal["agent", "expert"] = "agent"
    planner: PlannerConfig = PlannerConfig()  # form expert: the planner's limits
    agent: AgentSettings = AgentSettings()
    episode: EpisodeConfig = EpisodeConfig()
    faults: FaultConfig = FaultConfig()
    fault_injection: FaultInjection | None = None
    ray: RayConfig = RayConfig()
    store_images: bool = False  # every observation's PNG in the episode rows (the first one is always kept)
    shard_episodes: int = Field(200, ge=1)  # rows per Parquet shard (also flushed every 30 s)
    max_in_flight_per_actor: int = Field(2, ge=1, le=64)  # actor calls queued per actor
    episodes_per_call: int = Field(8, ge=1, le=256)  # episodes in one actor call

    @classmethod
    def of_job(cls, cfg, **more) -> RolloutSpec:
        """The spec of a job config that has the agent settings, ``memory_dir``, ``split``,
        ``episode``, ``faults`` and ``ray`` (collection, evaluation); ``more`` sets the rest."""
        fields = {k: getattr(cfg, k) for k in ("memory_dir", "split", "episode", "faults", "ray")}
        return cls(agent=cfg.agent_settings(), **fields, **more)

    def identity(self) -> dict:
        """What shapes an episode's outcome: episodes on disk are reused only under the same one.
        Explorer plans keep the identity they always had; MLLM budgets and retries may change."""
        if self.form == "expert":
            return {"form": "expert", "split": self.split, "planner": self.planner.identity(),
                    "store_images": self.store_images}  # fmt: skip
        ident = {
            "split": self.split,
            "memory_dir": str(self.memory_dir),
            "episode": self.episode.model_dump(mode="json"),
            "explorer": self.agent.explorer.model_dump(mode="json"),
        }
        if self.agent.uses_mllm():
            shaping = self.agent.mllm.model_dump(
                mode="json",
                include={
                    "backend",
                    "model_path",
                    "base_url",
                    "model",
                    "temperature",
                    "max_tokens",
                    "success_detection",
                    "max_images",
                    "image_detail",
                },
            )
            ident["policy"] = {"name": self.agent.policy, "abstraction": self.agent.abstraction, "mllm": shaping}
        return ident
