"""The babyai backend's capabilities (no minigrid import)."""

from __future__ import annotations

import re

from ..capabilities import Capabilities, GridCells, Vocabulary

_OBJ = r"(?:the )?([a-z]+ (?:ball|box|key|door))"

CAPABILITIES = Capabilities(
    backend="babyai",
    env="mart_dist.envs.babyai.env:BabyAIEnv",
    planner="mart_dist.envs.babyai.planner:run_bot",
    planner_source="babyai_bot",
    planner_code=("minigrid.utils.baby_ai_bot",),  # minigrid's BabyAIBot (its asserts fail on a task now and then)
    vocabulary=Vocabulary(
        object_id=re.compile(r"\b([a-z]+ (?:ball|box|key|door) \d+)\b"),
        object_name=re.compile(r"\b(?:the )?([a-z]+) (ball|box|key|door)\b"),
    ),
    policies=("explorer", "mllm"),
    start_timeout_s=lambda kwargs: 60.0,  # an in-process grid world: seconds at most
    instruction_grammar=(
        (re.compile(rf"^go to {_OBJ}$"), "goto"),
        (re.compile(rf"^where is {_OBJ}\??$"), "goto"),
        (re.compile(rf"^pick up {_OBJ}$"), "pickup"),
        (re.compile(rf"^open {_OBJ}$"), "open"),
        (re.compile(rf"^put {_OBJ} next to {_OBJ}$"), "put_next"),
    ),
    grid_cells=GridCells(),
)
