"""The AI2-THOR expert: metadata-based planning (the paper's "planner-based method").

Navigation: breadth-first search over the scene's reachable grid positions x headings with
``MoveAhead`` / ``RotateLeft_90`` / ``RotateRight_90`` to a pose within reach of the target
that faces it. Interactions are scripted per sub-task kind (open a closed receptacle before
putting, run the faucet to clean, close the fridge to cool, run the microwave to heat).
Everything goes through :class:`~mart_dist.envs.ai2thor.ThorEnv`'s text actions, so the
trajectory is exactly what an agent could have done; a sub-task the script cannot finish drops
the task (never a half-solved memory entry).
"""

from __future__ import annotations

import math
from collections import deque

SOURCE = "thor_planner"
_STEP = {0: (0, 1), 90: (1, 0), 180: (0, -1), 270: (-1, 0)}


def _key(x: float, z: float, grid: float) -> tuple[int, int]:
    return round(x / grid), round(z / grid)


def facing(agent: tuple[float, float], target: tuple[float, float]) -> int:
    """The heading (multiple of 90) that best faces ``target`` from ``agent``."""
    dx, dz = target[0] - agent[0], target[1] - agent[1]
    return int(round(math.degrees(math.atan2(dx, dz)) / 90.0) % 4) * 90


def plan_path(reachable: list[dict], start: dict, heading: int, target: dict, grid: float, reach: float) -> list[str] | None:
    """Shortest action list from (start, heading) to a reachable cell within ``reach`` metres of
    ``target`` (x/z), ending turned towards it; ``None`` when no such cell is reachable."""
    cells = {_key(p["x"], p["z"], grid) for p in reachable}
    s = _key(start["x"], start["z"], grid)
    goal_cells = {c for c in cells if math.dist((c[0] * grid, c[1] * grid), (target["x"], target["z"])) <= reach}
    if not goal_cells:
        return None
    begin = (s, int(heading) % 360)
    prev: dict = {begin: None}
    queue = deque([begin])
    while queue:
        state = queue.popleft()
        cell, h = state
        if cell in goal_cells:
            return _unwind(prev, state) + _turn(h, facing((cell[0] * grid, cell[1] * grid), (target["x"], target["z"])))
        for action, nxt in _moves(cell, h, cells):
            if nxt not in prev:
                prev[nxt] = (state, action)
                queue.append(nxt)
    return None


def _moves(cell, h, cells):
    yield "RotateLeft_90", (cell, (h - 90) % 360)
    yield "RotateRight_90", (cell, (h + 90) % 360)
    dx, dz = _STEP[h]
    ahead = (cell[0] + dx, cell[1] + dz)
    if ahead in cells:
        yield "MoveAhead", (ahead, h)


def _unwind(prev, state) -> list[str]:
    actions = []
    while prev[state] is not None:
        state, action = prev[state]
        actions.append(action)
    return actions[::-1]


def _turn(h: int, want: int) -> list[str]:
    diff = (want - h) % 360
    return {0: [], 90: ["RotateRight_90"], 180: ["RotateRight_90", "RotateRight_90"], 270: ["RotateLeft_90"]}[diff]


def interaction_script(sub: dict, obj_id: str, receptacle_id: str | None, state: dict) -> list[str]:
    """Text actions that complete sub-task ``sub`` once the agent faces the relevant object.

    ``state``: the metadata entry of the receptacle / appliance (isOpen, openable, ...), and
    ``faucet`` / ``appliance`` display ids where the kind needs them.
    """
    kind = sub["kind"]
    if kind == "navigate":
        return []
    if kind == "pickup":
        return [f"Take {obj_id}"]
    if kind == "put":
        opened = state.get("openable") and not state.get("isOpen")
        return [
            *([f"Open {receptacle_id}"] if opened else []),
            f"Put {obj_id} in {receptacle_id}",
            *([f"Close {receptacle_id}"] if opened else []),
        ]
    if kind == "clean":  # into the sink basin, run the faucet
        return [f"Put {obj_id} in {receptacle_id}", f"ToggleOn {state['faucet']}", f"ToggleOff {state['faucet']}"]
    if kind == "cool":  # into the fridge, closed
        return [f"Open {receptacle_id}", f"Put {obj_id} in {receptacle_id}", f"Close {receptacle_id}"]
    if kind == "heat":  # into the microwave, run it
        return [
            f"Open {receptacle_id}",
            f"Put {obj_id} in {receptacle_id}",
            f"Close {receptacle_id}",
            f"ToggleOn {receptacle_id}",
            f"ToggleOff {receptacle_id}",
        ]
    if kind == "open":
        return [f"Open {obj_id}"]
    if kind == "toggle_on":
        return [f"ToggleOn {obj_id}"]
    if kind == "slice":
        return [f"Slice {obj_id}"]
    raise ValueError(f"no script for sub-task kind {kind!r}")


APPLIANCE = {"clean": "SinkBasin", "cool": "Fridge", "heat": "Microwave"}


def run_planner(env, task, seed: int, max_steps: int):
    """Roll the planner out on a live :class:`ThorEnv`; returns observations, actions, success."""
    obs = env.reset(task, seed)
    observations, actions = [obs], []
    grid = env.controller_kwargs["gridSize"]
    reach = env.controller_kwargs["visibilityDistance"] * 0.9
    names = {oid: d for d, oid in env.ids.items()}
    for k, sub in enumerate(task.spec_dict["subtasks"]):
        meta = env.controller.last_event.metadata
        objects = {o["objectId"]: o for o in meta["objects"]}
        target_type = APPLIANCE.get(sub["kind"]) or (sub.get("receptacle") if sub["kind"] == "put" else sub["object"])
        goal = _nearest(objects, target_type, meta["agent"]["position"])
        obj = _nearest(objects, sub["object"], meta["agent"]["position"])
        if goal is None or obj is None:
            return observations, actions, False
        reachable = env.controller.step(action="GetReachablePositions").metadata["actionReturn"] or []
        path = plan_path(
            reachable, meta["agent"]["position"], int(round(meta["agent"]["rotation"]["y"])), goal["position"], grid, reach
        )
        if path is None:
            return observations, actions, False
        state = dict(goal)
        if sub["kind"] == "clean":
            faucet = _nearest(objects, "Faucet", goal["position"])
            state["faucet"] = names.get(faucet["objectId"]) if faucet else None
        script = interaction_script(sub, names[obj["objectId"]], names.get(goal["objectId"]), state)
        if sub["kind"] == "pickup":
            script = [*_open_parent(obj, objects, names), *script]
        for text in path + script:
            if len(actions) >= max_steps:
                return observations, actions, False
            obs, info = env.step(text)
            observations.append(obs)
            actions.append(text)
            if info.success:
                return observations, actions, True
        if not info.subtasks_done[k]:
            return observations, actions, False
    return observations, actions, False


def _nearest(objects: dict, object_type: str | None, position: dict) -> dict | None:
    found = [o for o in objects.values() if o["objectType"] == object_type]
    key = lambda o: math.dist((o["position"]["x"], o["position"]["z"]), (position["x"], position["z"]))  # noqa: E731
    return min(found, key=key) if found else None


def _open_parent(obj: dict, objects: dict, names: dict) -> list[str]:
    for parent in obj.get("parentReceptacles") or []:
        p = objects.get(parent, {})
        if p.get("openable") and not p.get("isOpen"):
            return [f"Open {names[parent]}"]
    return []
