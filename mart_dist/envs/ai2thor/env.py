"""The ``ai2thor`` backend: AI2-THOR's ``Controller`` behind the text action protocol (paper 4.1).

Translation (text action -> THOR call), numeric object IDs, feedback text and the success rules
are pure functions of ``event.metadata`` (the documented format: ``objects`` with ``objectId``,
``objectType``, ``visible``, ``distance``, ``isPickedUp``, ``isOpen``, ``isToggled``,
``isSliced``, ``isDirty``, ``isCooked``, ``temperature``, ``parentReceptacles``,
``receptacleObjectIds``; ``inventoryObjects``; ``agent``; ``lastActionSuccess``;
``errorMessage``), so they are tested on recorded metadata without a Unity build.

IDs: each object type's instances are numbered in ``objectId`` order when a scene is reset
(``Mug 1``, ``Mug 2``); the numbering is stable for the episode. Sub-task success comes from
metadata, never from a model: navigate = the target is visible within ``nav_distance`` metres;
pickup = it is held; put = the receptacle holds it; clean / cool / heat = the object state
(``isDirty`` false / ``temperature`` Cold / ``isCooked`` or Hot) or, for objects without that
state, having been in a running sink basin / a closed fridge / a running microwave (tracked).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...records import Task
from ..base import Observation, SimulatorError, SimulatorUnavailable, StepInfo, match_action
from .settings import ThorSettings

ACTION_TEMPLATES = [
    "MoveAhead",
    "RotateLeft_<degrees>",
    "RotateRight_<degrees>",
    "LookUp",
    "LookDown",
    "Take <object id>",
    "Put <object id> on <receptacle id>",
    "Put <object id> in <receptacle id>",
    "Open <object id>",
    "Close <object id>",
    "ToggleOn <object id>",
    "ToggleOff <object id>",
    "Slice <object id>",
]

_ID = r"([a-z][a-z0-9]*(?: [a-z][a-z0-9]*)* \d+)"
_PATTERNS = [
    (re.compile(r"^moveahead$"), "MoveAhead"),
    (re.compile(r"^rotate(left|right)(?:_(\d+))?$"), "Rotate"),
    (re.compile(r"^look(up|down)(?:_(\d+))?$"), "Look"),
    (re.compile(rf"^(?:take|pickup|pick up) {_ID}$"), "Take"),
    (re.compile(rf"^put {_ID} (?:on|in|into|onto) {_ID}$"), "Put"),
    (re.compile(rf"^open {_ID}$"), "Open"),
    (re.compile(rf"^close {_ID}$"), "Close"),
    (re.compile(rf"^toggle ?on {_ID}$"), "ToggleOn"),
    (re.compile(rf"^toggle ?off {_ID}$"), "ToggleOff"),
    (re.compile(rf"^slice {_ID}$"), "Slice"),
]
_OBJECT_ACTIONS = {
    "Take": "PickupObject",
    "Open": "OpenObject",
    "Close": "CloseObject",
    "ToggleOn": "ToggleObjectOn",
    "ToggleOff": "ToggleObjectOff",
    "Slice": "SliceObject",
}


class ThorBuildMissing(SimulatorUnavailable):
    """No AI2-THOR Unity build for this machine: say how to get one instead of ai2thor's message."""


def parse_action(text: str) -> tuple[str, tuple[str, ...]] | None:
    return match_action(text, _PATTERNS)


def assign_ids(objects: list[dict]) -> dict[str, str]:
    """Display id ('mug 1', lower case) -> THOR objectId, numbered per type in objectId order."""
    by_type: dict[str, list[str]] = {}
    for o in sorted(objects, key=lambda o: o["objectId"]):
        by_type.setdefault(o["objectType"], []).append(o["objectId"])
    return {f"{_words(t)} {i}": oid for t, ids in by_type.items() for i, oid in enumerate(ids, 1)}


def _words(object_type: str) -> str:
    """'CoffeeMachine' -> 'coffeemachine' (one word, so ids stay 'coffeemachine 1')."""
    return object_type.lower()


def to_thor(verb: str, args: tuple[str, ...], ids: dict[str, str], rotate_step: int, look_step: int = 30) -> dict[str, Any]:
    """The ``controller.step`` arguments for a parsed action; KeyError names an unknown id."""
    if verb == "MoveAhead":
        return {"action": "MoveAhead"}
    if verb in ("Rotate", "Look"):
        direction = args[0]
        degrees = int(args[1]) if len(args) > 1 else (rotate_step if verb == "Rotate" else look_step)
        name = {"left": "RotateLeft", "right": "RotateRight", "up": "LookUp", "down": "LookDown"}[direction]
        return {"action": name, "degrees": degrees}
    if verb == "Put":
        _resolve(ids, args[0])  # the held object must exist; THOR puts whatever is held
        return {"action": "PutObject", "objectId": _resolve(ids, args[1])}
    return {"action": _OBJECT_ACTIONS[verb], "objectId": _resolve(ids, args[0])}


def _resolve(ids: dict[str, str], display: str) -> str:
    try:
        return ids[display]
    except KeyError:
        raise KeyError(f"no object '{display}' in this scene") from None


def _display_of(ids: dict[str, str]) -> dict[str, str]:
    return {oid: " ".join(w.capitalize() if not w.isdigit() else w for w in d.split(" ")) for d, oid in ids.items()}


def feedback_text(metadata: dict, ids: dict[str, str], action: str | None, types: dict[str, str] | None = None) -> str:
    """What the agent reads: the last action's result, visible objects with IDs, what it holds."""
    names = _display_of(ids)
    types = types or {o["objectId"]: o["objectType"] for o in metadata.get("objects", [])}
    lines = []
    if action is not None:
        if metadata.get("lastActionSuccess", True):
            lines.append(f"{action}: done.")
        else:
            lines.append(f"{action}: failed ({metadata.get('errorMessage') or 'no reason given'}).")
    visible = sorted((o for o in metadata.get("objects", []) if o.get("visible")), key=lambda o: o.get("distance", 0.0))
    if visible:
        parts = [f"{_pretty(names, types, o['objectId'])} ({o.get('distance', 0.0):.1f} m{_state(o)})" for o in visible]
        lines.append("You see: " + ", ".join(parts) + ".")
    else:
        lines.append("You see no objects.")
    held = metadata.get("inventoryObjects") or []
    lines.append(
        "You hold " + ", ".join(_pretty(names, types, h["objectId"]) for h in held) + "." if held else "You hold nothing."
    )
    return " ".join(lines)


def _pretty(names: dict[str, str], types: dict[str, str], object_id: str) -> str:
    return names.get(object_id, types.get(object_id, object_id))


def _state(o: dict) -> str:
    flags = [
        ("open", o.get("isOpen")),
        ("on", o.get("isToggled")),
        ("sliced", o.get("isSliced")),
        ("dirty", o.get("isDirty")),
        ("cooked", o.get("isCooked")),
    ]
    return "".join(f", {name}" for name, on in flags if on)


# -- success rules -----------------------------------------------------------------------------
@dataclass
class Tracked:
    """Object ids that have been cleaned / cooled / heated by appliance (for objects without that state)."""

    cleaned: set[str] = field(default_factory=set)
    cooled: set[str] = field(default_factory=set)
    heated: set[str] = field(default_factory=set)

    def update(self, metadata: dict) -> None:
        objects = {o["objectId"]: o for o in metadata.get("objects", [])}
        for o in objects.values():
            for parent in o.get("parentReceptacles") or []:
                p = objects.get(parent, {})
                kind = p.get("objectType")
                if kind == "SinkBasin" and _faucet_on(objects):
                    self.cleaned.add(o["objectId"])
                elif kind == "Fridge" and not p.get("isOpen", False):
                    self.cooled.add(o["objectId"])
                elif kind == "Microwave" and p.get("isToggled", False):
                    self.heated.add(o["objectId"])


def _faucet_on(objects: dict[str, dict]) -> bool:
    return any(o.get("objectType") == "Faucet" and o.get("isToggled") for o in objects.values())


def _of_type(metadata: dict, object_type: str) -> list[dict]:
    return [o for o in metadata.get("objects", []) if o["objectType"] == object_type]


def subtask_done(sub: dict, metadata: dict, tracked: Tracked, nav_distance: float = 1.0) -> bool:
    """Sub-task ``sub`` ({'kind', 'object', 'receptacle'}) is done in this state."""
    kind, target = sub["kind"], sub["object"]
    objs = _of_type(metadata, target)
    held = {h["objectId"] for h in metadata.get("inventoryObjects") or []}
    if kind == "navigate":
        return any(o.get("visible") and o.get("distance", 1e9) <= nav_distance for o in objs)
    if kind == "pickup":
        return any(o["objectId"] in held for o in objs)
    if kind == "put":
        receptacles = {r["objectId"] for r in _of_type(metadata, sub["receptacle"])}
        return any(receptacles & set(o.get("parentReceptacles") or []) for o in objs)
    if kind == "clean":
        return any((o.get("dirtyable") and not o.get("isDirty")) or o["objectId"] in tracked.cleaned for o in objs)
    if kind == "cool":
        return any(o.get("temperature") == "Cold" or o["objectId"] in tracked.cooled for o in objs)
    if kind == "heat":
        return any(o.get("isCooked") or o.get("temperature") == "Hot" or o["objectId"] in tracked.heated for o in objs)
    if kind in ("open", "toggle_on", "slice"):
        state = {"open": "isOpen", "toggle_on": "isToggled", "slice": "isSliced"}[kind]
        return any(o.get(state) for o in objs)
    raise ValueError(f"unknown ai2thor sub-task kind {kind!r}")


# -- the environment ---------------------------------------------------------------------------
def gpu_device() -> int | None:
    """The physical GPU index for Unity's Vulkan device.

    Ray sets CUDA_VISIBLE_DEVICES for an actor with ``num_gpus``; Vulkan ignores that variable
    and enumerates every GPU, so the index to hand to ai2thor is the physical one listed there.
    """
    first = os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",")[0].strip()
    return int(first) if first.isdigit() else None


class ThorEnv:
    """:class:`~mart_dist.envs.base.Environment` over ``ai2thor.controller.Controller``."""

    name = "ai2thor"

    def __init__(self, announce_subtasks: bool = True, **settings: Any):
        self.settings = st = ThorSettings(**settings)
        self.rotate_step = st.rotate_step_degrees
        self.announce_subtasks = announce_subtasks
        self.nav_distance = st.nav_distance
        self.controller_kwargs: dict[str, Any] = {
            "width": st.width,
            "height": st.height,
            "gridSize": st.grid_size,
            "rotateStepDegrees": st.rotate_step_degrees,
            "visibilityDistance": st.visibility_distance,
            "fieldOfView": st.field_of_view,
            "snapToGrid": st.snap_to_grid,
            "server_start_timeout": st.start_timeout_s,
        }
        if st.commit_id:
            self.controller_kwargs["commit_id"] = st.commit_id
        if st.local_executable_path:
            self.controller_kwargs["local_executable_path"] = st.local_executable_path
        if st.platform == "CloudRendering":
            self.controller_kwargs["platform"] = "CloudRendering"
            device = gpu_device()
            if device is not None:
                self.controller_kwargs["gpu_device"] = device
        elif st.x_display:
            self.controller_kwargs["x_display"] = st.x_display
        self.controller = None
        self.task: Task | None = None

    def _start(self, scene: str):
        try:
            from ai2thor.controller import Controller
        except ImportError:
            raise ThorBuildMissing("the ai2thor package is not installed: pip install 'mart-dist[ai2thor]'") from None
        import ai2thor.platform

        kwargs = dict(self.controller_kwargs)
        if "platform" in kwargs:  # ai2thor wants the platform class, not its name
            kwargs["platform"] = getattr(ai2thor.platform, kwargs["platform"])
        try:
            self.controller = _simulator_call(Controller, scene=scene, **kwargs)
        except ValueError as e:
            if "no build exists" in str(e) or "Invalid commit_id" in str(e):
                raise ThorBuildMissing(missing_build_message(self.controller_kwargs, e)) from None
            raise

    def reset(self, task: Task, seed: int) -> Observation:
        spec = task.spec_dict
        if self.controller is None:
            self._start(spec["scene"])
        else:
            _simulator_call(self.controller.reset, scene=spec["scene"])
        event = _simulator_call(self.controller.step, action="GetReachablePositions")
        positions = event.metadata["actionReturn"] or []
        if positions:  # a random start pose per episode seed, as the paper's memory does
            rng = np.random.default_rng(seed)
            p = positions[int(rng.integers(len(positions)))]
            rotation = {"x": 0, "y": int(rng.integers(4)) * 90, "z": 0}
            event = _simulator_call(self.controller.step, action="Teleport", position=p, rotation=rotation)
        self.task, self.spec = task, spec
        self.ids = assign_ids(event.metadata["objects"])
        self.types = {o["objectId"]: o["objectType"] for o in event.metadata["objects"]}
        self.tracked = Tracked()
        self.done = [False] * len(spec["subtasks"])
        self.current = 0
        return self._observe(event, None)

    def step(self, action: str) -> tuple[Observation, StepInfo]:
        if self.controller is None or self.task is None:
            raise RuntimeError("step() before reset()")
        index = self.current
        parsed = parse_action(action)
        if parsed is None:
            return self._invalid(index, action, f"'{action}' is not an action; use one of: {', '.join(ACTION_TEMPLATES)}")
        try:
            call = to_thor(*parsed, self.ids, self.rotate_step)
        except KeyError as e:
            return self._invalid(index, action, str(e.args[0]))
        event = _simulator_call(self.controller.step, **call)
        self.tracked.update(event.metadata)
        done_now = subtask_done(self.spec["subtasks"][index], event.metadata, self.tracked, self.nav_distance)
        if done_now:
            self.done[index] = True
            self.current = min(index + 1, len(self.done) - 1)
        ok = bool(event.metadata.get("lastActionSuccess", True))
        info = StepInfo(ok, None if ok else event.metadata.get("errorMessage"), index, done_now, list(self.done), all(self.done))
        obs = self._observe(event, action)
        if done_now and self.announce_subtasks:
            obs.feedback += f" Sub-task {index + 1} complete."
        return obs, info

    def _invalid(self, index: int, action: str, why: str) -> tuple[Observation, StepInfo]:
        event = self.controller.last_event
        obs = self._observe(event, None)
        obs.feedback = f"{action}: invalid ({why}). " + obs.feedback
        return obs, StepInfo(False, why, index, False, list(self.done), all(self.done))

    def _observe(self, event, action: str | None) -> Observation:
        meta = event.metadata
        agent = meta.get("agent", {})
        visible = [
            {
                "id": _display_of(self.ids).get(o["objectId"], o["objectId"]),
                "type": o["objectType"],
                "position": o.get("position"),
                "distance": o.get("distance"),
            }
            for o in meta.get("objects", [])
            if o.get("visible")
        ]
        held = [_display_of(self.ids).get(h["objectId"], h["objectId"]) for h in meta.get("inventoryObjects") or []]
        metadata = {
            "agent": {
                "position": agent.get("position"),
                "rotation": agent.get("rotation"),
                "horizon": agent.get("cameraHorizon"),
            },
            "visible": visible,
            "held": held,
            "subtasks_done": list(self.done),
            "scene": meta.get("sceneName"),
        }
        return Observation(np.asarray(event.frame, dtype=np.uint8), feedback_text(meta, self.ids, action, self.types), metadata)

    def action_templates(self) -> list[str]:
        return list(ACTION_TEMPLATES)

    def close(self) -> None:
        if self.controller is not None:
            try:
                self.controller.stop()
            finally:
                self.controller = None

    def __del__(self):  # never leak a Unity process, also when the actor exits without close()
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


# what ai2thor raises when Unity died, hung or dropped its socket/FIFO
_BROKEN = (TimeoutError, ConnectionError, BrokenPipeError, EOFError, OSError, RuntimeError)


def _simulator_call(fn, *args: Any, **kwargs: Any):
    """``fn`` with the simulator's own failures as :class:`SimulatorError` (restart and retry)."""
    try:
        return fn(*args, **kwargs)
    except _BROKEN as e:
        raise SimulatorError(f"ai2thor: {type(e).__name__}: {e}") from e


def missing_build_message(kwargs: dict, err: Exception) -> str:
    platform = kwargs.get("platform", "Linux64 (X display)")
    return (
        f"no AI2-THOR Unity build is available for platform {platform} on this machine "
        f"(ai2thor said: {err}). ai2thor downloads its build on first use; this machine cannot reach "
        "its servers. Either pre-fetch the build on a machine with internet access and copy ~/.ai2thor "
        'here (python -c "from ai2thor.controller import Controller; from ai2thor.platform import CloudRendering; '
        'Controller(platform=CloudRendering).stop()"), or set ai2thor.local_executable_path in the job config to '
        "at an unpacked build (thor-<platform>-<commit>/thor-<platform>-<commit>). CloudRendering needs a GPU "
        "with Vulkan (apt-get install libvulkan1 mesa-vulkan-drivers)."
    )
