"""The ai2thor backend's capabilities (no ai2thor import)."""

from __future__ import annotations

import re

from ..capabilities import Capabilities, Vocabulary

CAPABILITIES = Capabilities(
    backend="ai2thor",
    env="mart_dist.envs.ai2thor.env:ThorEnv",
    planner="mart_dist.envs.ai2thor.planner:run_planner",
    planner_source="thor_planner",
    # the metadata planner is this project's code, but a planner: its search over one scene's
    # metadata failing (an object without a display id, a missing field) is that task's failure
    planner_code=("mart_dist.envs.ai2thor.planner",),
    vocabulary=Vocabulary(
        # ThorEnv numbers each object type's instances: 'Mug 1', 'CoffeeMachine 2' (lower-cased here)
        object_id=re.compile(r"\b([a-z][a-z0-9]* \d+)\b"),
        object_name=None,  # object types are one word already ('coffeemachine'): nothing to fuse
    ),
    policies=("mllm",),
    start_timeout_s=lambda kwargs: float(kwargs.get("start_timeout_s", 300.0)),  # Unity's first start
    notes={"explorer": "it needs a grid map and BabyAI's instruction grammar; use policy: mllm"},
)
