"""The ``babyai`` backend: minigrid's BabyAI ``RoomGridLevel`` behind the text action protocol.

Scenes and tasks come from :mod:`.benchmark` (the task's ``spec``); success and sub-task
success come from BabyAI's own verifier classes (``GoToInstr``, ``PickupInstr``, ``OpenInstr``,
``PutNextInstr``), one per sub-task, checked after every primitive action.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from minigrid.core.world_object import Ball, Box, Key
from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
from minigrid.envs.babyai.core.verifier import (
    GoToInstr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
)

from ...records import Task
from ..base import DeferredObservation, Observation, StepInfo, match_action
from .capabilities import CAPABILITIES

CELLS = CAPABILITIES.grid_cells

_OBJ_CLASSES = {"ball": Ball, "box": Box, "key": Key}
DIR_NAMES = ("east", "south", "west", "north")
ACTION_TEMPLATES = [
    "MoveAhead",
    "RotateLeft_90",
    "RotateRight_90",
    "Take <object id>",
    "Put <object id> next to <object id>",
    "Put <object id>",
    "Open <door id>",
    "Close <door id>",
]

_ID = r"([a-z]+ [a-z]+ \d+)"
_PATTERNS = [
    (re.compile(r"^moveahead$"), "forward"),
    (re.compile(r"^rotate(left|right)(?:_(\d+))?$"), "rotate"),
    (re.compile(rf"^(?:take|pickup|pick up) {_ID}$"), "take"),
    (re.compile(rf"^put {_ID} next to {_ID}$"), "put_next"),
    (re.compile(rf"^put {_ID}(?: down)?$"), "put"),
    (re.compile(rf"^open {_ID}$"), "open"),
    (re.compile(rf"^close {_ID}$"), "close"),
]


def parse_action(text: str) -> tuple[str, tuple[str, ...]] | None:
    return match_action(text, _PATTERNS)


def instr_for(sub: dict):
    desc = ObjDesc(sub["obj"][0], sub["obj"][1])
    kind = sub["kind"]
    if kind == "goto":
        return GoToInstr(desc)
    if kind == "pickup":
        return PickupInstr(desc)
    if kind == "open":
        return OpenInstr(desc)
    if kind == "put_next":
        return PutNextInstr(desc, ObjDesc(sub["fixed"][0], sub["fixed"][1]))
    raise ValueError(f"unknown sub-task kind {kind!r}")


class SceneLevel(RoomGridLevel):
    """A BabyAI level whose layout is fixed by a task spec; only the agent's start is random."""

    def __init__(self, spec: dict[str, Any], view_size: int = 7):
        self.spec = spec
        super().__init__(
            room_size=spec["room_size"],
            num_rows=spec["num_rows"],
            num_cols=spec["num_cols"],
            max_steps=10**6,  # the episode runner owns the horizon
            agent_view_size=view_size,
        )

    def gen_mission(self):
        for d in self.spec["doors"]:
            i, j = d["room"]
            room = self.get_room(i, j)
            room.door_pos[d["dir"]] = tuple(d["pos"])
            self.add_door(i, j, door_idx=d["dir"], color=d["color"], locked=False)
        for o in self.spec["objects"]:
            obj = _OBJ_CLASSES[o["type"]](o["color"])
            x, y = o["pos"]
            self.put_obj(obj, x, y)
            self.room_from_pos(x, y).objs.append(obj)
        self.place_agent(*self.spec["start_room"])
        # BabyAI's grammar nests at most two clauses, so the mission is the current sub-task
        # (BabyAIEnv moves it on with the task, for minigrid's planner); progress is verified by
        # BabyAIEnv's own instances.
        self.instrs = instr_for(self.spec["subtasks"][0])

    def validate_instrs(self, instr):
        # Layouts were validated at generation time (connectivity, unique targets).
        return None

    def gen_obs(self):
        # minigrid's own observation, made on every step and reset: BabyAIEnv reads none of it
        # (its observation comes from gen_obs_grid), and encoding it is a fifth of a rollout's time
        return {}


class BabyAIEnv:
    """:class:`~mart_dist.envs.base.Environment` over :class:`SceneLevel`."""

    name = "babyai"

    def __init__(
        self, tile_size: int = 8, first_observation: str = "panorama", view_size: int = 7, announce_subtasks: bool = True
    ):
        self.tile_size = tile_size
        self.announce_subtasks = announce_subtasks
        self.view_size = view_size
        self.first_observation = first_observation
        self.level: SceneLevel | None = None
        self.task: Task | None = None

    # -- protocol ---------------------------------------------------------------------------
    def reset(self, task: Task, seed: int) -> Observation:
        self.task = task
        spec = task.spec_dict
        self.level = SceneLevel(spec, self.view_size)
        self.level.reset(seed=int(seed))
        self._ids = self._assign_ids()
        self._verifiers = [instr_for(s) for s in spec["subtasks"]]
        self._done = [False] * len(self._verifiers)
        self._current = 0
        self._verifiers[0].reset_verifier(self.level)
        if self.first_observation == "panorama":
            return self._panorama()
        return self._observe("You are at the start of the task.")

    def step(self, action: str) -> tuple[Observation, StepInfo]:
        if self.level is None:
            raise RuntimeError("step() before reset()")
        index = self._current
        if index >= len(self._verifiers):
            return self._result(index, False, False, "the task is already complete")
        parsed = parse_action(action)
        if parsed is None:
            return self._result(
                index, False, False, f"cannot parse action {action!r}; valid forms: {', '.join(ACTION_TEMPLATES)}"
            )
        primitive, error = self._translate(*parsed)
        if error:
            return self._result(index, False, False, error)
        self.level.step(primitive)
        if primitive == self.level.actions.drop:
            self.level.update_objs_poss(self._verifiers[index])
        status = self._verifiers[index].verify(primitive)
        done_now = status == "success"
        if done_now:
            self._done[index] = True
            self._current += 1
            if self._current < len(self._verifiers):
                self._verifiers[self._current].reset_verifier(self.level)
                self.level.instrs = instr_for(self.task.spec_dict["subtasks"][self._current])
                self.level.instrs.reset_verifier(self.level)
        return self._result(index, True, done_now, None, action)

    def action_templates(self) -> list[str]:
        return list(ACTION_TEMPLATES)

    def close(self) -> None:
        if self.level is not None:
            self.level.close()
        self.level = None

    # -- actions ----------------------------------------------------------------------------
    def _translate(self, verb: str, args: tuple[str, ...]):
        lv = self.level
        A = lv.actions
        if verb == "forward":
            front = lv.grid.get(*lv.front_pos)
            if front is not None and not front.can_overlap():
                what = "a closed door" if front.type == "door" else f"the {self._describe(front)}"
                return None, f"cannot move ahead: blocked by {what}"
            return A.forward, None
        if verb == "rotate":
            if len(args) > 1 and args[1] != "90":
                return None, f"can only rotate by 90 degrees, not {args[1]}"
            return (A.left if args[0] == "left" else A.right), None
        front = lv.grid.get(*lv.front_pos)
        if verb == "take":
            obj, err = self._lookup(args[0])
            if err:
                return None, err
            if lv.carrying is not None:
                return None, f"cannot take {args[0]}: already holding {self._describe(lv.carrying)}"
            if obj.type == "door":
                return None, f"cannot take {args[0]}: doors cannot be picked up"
            if front is not obj:
                return None, f"cannot take {args[0]}: it is not directly in front of you"
            return A.pickup, None
        if verb in ("put", "put_next"):
            held, err = self._lookup(args[0])
            if err:
                return None, err
            if lv.carrying is not held:
                return None, f"cannot put {args[0]}: you are not holding it"
            if front is not None:
                return None, "cannot put anything down: the cell in front of you is not empty"
            if verb == "put_next":
                other, err = self._lookup(args[1])
                if err:
                    return None, err
                fx, fy = lv.front_pos
                ox, oy = other.cur_pos
                if abs(fx - ox) + abs(fy - oy) != 1:
                    return None, f"cannot put {args[0]} next to {args[1]}: the cell in front of you is not next to it"
            return A.drop, None
        # open / close
        obj, err = self._lookup(args[0])
        if err:
            return None, err
        if obj.type != "door":
            return None, f"cannot {verb} {args[0]}: only doors can be opened or closed"
        if front is not obj:
            return None, f"cannot {verb} {args[0]}: it is not directly in front of you"
        if obj.is_open == (verb == "open"):
            return None, f"cannot {verb} {args[0]}: it is already {'open' if obj.is_open else 'closed'}"
        return A.toggle, None

    def _lookup(self, object_id: str):
        for obj, oid in self._ids.items():
            if oid == object_id:
                held = self.level.carrying is obj
                if not held and obj.cur_pos is None:
                    break
                return obj, None
        return None, f"there is no object '{object_id}' in this scene"

    # -- observations -----------------------------------------------------------------------
    def _assign_ids(self) -> dict:
        """Numeric IDs per colour+type in scene order: stable within (and across) episodes of a scene."""
        objs = [self.level.grid.get(x, y) for y in range(self.level.grid.height) for x in range(self.level.grid.width)]
        objs = [o for o in objs if o is not None and o.type in ("ball", "box", "key", "door")]
        counts: dict[str, int] = {}
        ids = {}
        for o in objs:
            key = f"{o.color} {o.type}"
            counts[key] = counts.get(key, 0) + 1
            ids[o] = f"{key} {counts[key]}"
        return ids

    def _describe(self, obj) -> str:
        return self._ids.get(obj, f"{obj.color} {obj.type}")

    def _view_cells(self, vis: np.ndarray) -> list[tuple[int, int]]:
        """The world cells the agent sees (``vis``: gen_obs_grid's mask), in row order: each view
        cell mapped to the world as minigrid's get_view_coords inverts it, off-grid ones dropped."""
        lv = self.level
        n, half = lv.agent_view_size, lv.agent_view_size // 2
        (dx, dy), (rx, ry) = (int(v) for v in lv.dir_vec), (int(v) for v in lv.right_vec)
        ax, ay = (int(v) for v in lv.agent_pos)
        tx, ty = ax + dx * (n - 1) - rx * half, ay + dy * (n - 1) - ry * half  # view (0, 0) in the world
        w, h = lv.grid.width, lv.grid.height
        seen = []
        for vx, vy in zip(*np.nonzero(vis)):
            x, y = tx + int(vx) * rx - int(vy) * dx, ty + int(vx) * ry - int(vy) * dy
            if 0 <= x < w and 0 <= y < h:
                seen.append((y, x))
        return [(x, y) for y, x in sorted(seen)]

    def _visible(self, vis: np.ndarray) -> tuple[list[dict], list[list[int]]]:
        objects, cells = [], []
        for x, y in self._view_cells(vis):
            cell = self.level.grid.get(x, y)
            if cell is None:
                cells.append([x, y, CELLS.floor])
            elif cell.type == "wall":
                cells.append([x, y, CELLS.wall])
            elif cell.type == "door":
                cells.append([x, y, CELLS.door_open if cell.is_open else CELLS.door_closed])
                objects.append(self._object_entry(cell, x, y))
            else:
                cells.append([x, y, CELLS.object])
                objects.append(self._object_entry(cell, x, y))
        return objects, cells

    def _object_entry(self, obj, x: int, y: int) -> dict:
        entry = {"id": self._describe(obj), "type": obj.type, "color": obj.color, "x": int(x), "y": int(y)}
        if obj.type == "door":
            entry["open"] = bool(obj.is_open)
        return entry

    def _relative(self, x: int, y: int) -> str:
        lv = self.level
        dx, dy = x - lv.agent_pos[0], y - lv.agent_pos[1]
        fwd = int(dx * lv.dir_vec[0] + dy * lv.dir_vec[1])
        right = int(dx * lv.right_vec[0] + dy * lv.right_vec[1])
        parts = []
        if fwd:
            parts.append(f"{abs(fwd)} {'ahead' if fwd > 0 else 'behind'}")
        if right:
            parts.append(f"{abs(right)} {'right' if right > 0 else 'left'}")
        return ", ".join(parts) or "here"

    def _objects_text(self, objects: list[dict]) -> str:
        if not objects:
            return "You see no objects."
        items = []
        for o in sorted(objects, key=lambda o: o["id"]):
            state = f", {'open' if o['open'] else 'closed'}" if "open" in o else ""
            items.append(f"{o['id']} ({self._relative(o['x'], o['y'])}{state})")
        return "You see: " + "; ".join(items) + "."

    def _metadata(self, objects, cells) -> dict[str, Any]:
        lv = self.level
        room = lv.room_from_pos(*lv.agent_pos)
        rs = lv.room_size
        return {
            "agent": {"x": int(lv.agent_pos[0]), "y": int(lv.agent_pos[1]), "dir": int(lv.agent_dir)},
            "room": [int(room.top[0] // (rs - 1)), int(room.top[1] // (rs - 1))],
            "grid": [int(lv.grid.width), int(lv.grid.height)],
            "carrying": self._describe(lv.carrying) if lv.carrying is not None else None,
            "visible": objects,
            "cells": cells,
            "subtask_index": self._current,
            "subtasks_done": list(self._done),
        }

    def _holding_text(self) -> str:
        c = self.level.carrying
        return f"You are holding {self._describe(c)}." if c is not None else "You are holding nothing."

    def _pose(self) -> tuple:
        lv = self.level
        return tuple(int(v) for v in (*lv.dir_vec, *lv.right_vec, *lv.agent_pos))

    def _pov_later(self, view: tuple):
        """``_pov`` of this view as a contiguous uint8 image, drawn when asked: the view's cells as
        they are now (a door opened later stays closed here) and the agent's pose."""
        from minigrid.core.grid import Grid

        grid, visible = view
        cells, pose = grid.encode(), self._pose()
        return lambda: np.ascontiguousarray(self._pov((Grid.decode(cells)[0], visible), pose), dtype=np.uint8)

    def _pov(self, view: tuple, pose: tuple | None = None) -> np.ndarray:
        """The egocentric render of ``view`` (gen_obs_grid's grid and mask, as minigrid's
        get_pov_render draws it) from ``pose`` (the agent's now by default); with the spec's
        ``floors`` (benchmark ``room_colours``) every visible empty floor tile takes its room's colour."""
        lv, ts = self.level, self.tile_size
        grid, visible = view
        n = lv.agent_view_size
        image = _render(grid, ts, (n // 2, n - 1), 3, visible)
        floors = lv.spec.get("floors")
        if not floors:
            return image
        dx, dy, rx, ry, ax, ay = pose or self._pose()
        size, half = lv.agent_view_size, lv.agent_view_size // 2
        tx, ty = ax + dx * (size - 1) - rx * half, ay + dy * (size - 1) - ry * half  # view (0, 0) in the world
        step = lv.spec["room_size"] - 1
        image = image.copy()
        for vx in range(size):
            for vy in range(size):
                x, y = tx + vx * rx - vy * dx, ty + vx * ry - vy * dy  # view (vx, vy) -> world (x, y)
                if not visible[vx, vy] or grid.get(vx, vy) is not None or (vx, vy) == (half, size - 1):
                    continue
                i, j = min(x // step, lv.num_cols - 1), min(y // step, lv.num_rows - 1)
                image[vy * ts + 1 : (vy + 1) * ts, vx * ts + 1 : (vx + 1) * ts] = floors[j][i]
        return image

    def _observe(self, first_line: str) -> Observation:
        view = self.level.gen_obs_grid()  # once: for what is seen and for the render
        objects, cells = self._visible(view[1])
        facing = DIR_NAMES[self.level.agent_dir]
        feedback = f"{first_line} You face {facing}. {self._objects_text(objects)} {self._holding_text()}"
        return DeferredObservation(self._pov_later(view), feedback, self._metadata(objects, cells))

    def _panorama(self) -> Observation:
        """The first observation looks around once (front, right, back, left), as a THOR first
        image shows the room: without it no retriever could tell which scene the agent is in."""
        lv = self.level
        start_dir = lv.agent_dir
        images, objects, cells = [], {}, {}
        for k in range(4):
            lv.agent_dir = (start_dir + k) % 4
            view = lv.gen_obs_grid()
            images.append(self._pov(view))
            objs, cs = self._visible(view[1])
            objects.update({(o["x"], o["y"]): o for o in objs})
            cells.update({(c[0], c[1]): c for c in cs})
        lv.agent_dir = start_dir
        top = np.concatenate([images[0], images[1]], axis=1)
        bottom = np.concatenate([images[2], images[3]], axis=1)
        image = np.ascontiguousarray(np.concatenate([top, bottom], axis=0), dtype=np.uint8)
        obj_list = list(objects.values())
        feedback = (
            f"You look around the room you start in. You face {DIR_NAMES[start_dir]}. "
            f"{self._objects_text(obj_list)} {self._holding_text()}"
        )
        return Observation(image, feedback, self._metadata(obj_list, list(cells.values())))

    def _result(self, index: int, valid: bool, done_now: bool, error: str | None, action: str = ""):
        if valid:
            head = f"Last action '{action}' succeeded."
            if done_now and self.announce_subtasks:
                head += f" Sub-task {index + 1} complete."
        else:
            head = f"Last action failed: {error}."
        obs = self._observe(head)
        info = StepInfo(
            valid=valid,
            error=error,
            subtask_index=index,
            subtask_done=done_now,
            subtasks_done=list(self._done),
            success=all(self._done),
        )
        return obs, info

    def action_text(self, primitive: int, prefer_next_to: str | None = None) -> str | None:
        """The text action for a minigrid primitive (how planner trajectories are recorded); None
        for a primitive that no text action says here (minigrid's no-ops: pickup facing nothing)."""
        lv = self.level
        A = lv.actions
        front = lv.grid.get(*lv.front_pos)
        if primitive == A.left:
            return "RotateLeft_90"
        if primitive == A.right:
            return "RotateRight_90"
        if primitive == A.forward:
            return "MoveAhead"
        if primitive == A.pickup and front is not None:
            return f"Take {self._describe(front)}"
        if primitive == A.toggle and front is not None:
            return f"{'Close' if getattr(front, 'is_open', False) else 'Open'} {self._describe(front)}"
        if primitive == A.drop and lv.carrying is not None:
            held = self._describe(lv.carrying)
            fx, fy = lv.front_pos
            near = []
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                cell = lv.grid.get(fx + dx, fy + dy)
                if cell is not None and cell.type in _OBJ_CLASSES and cell is not lv.carrying:
                    near.append(self._describe(cell))
            if near:
                name = next((n for n in near if prefer_next_to and n.startswith(prefer_next_to + " ")), near[0])
                return f"Put {held} next to {name}"
            return f"Put {held}"
        return None

    def mission_surface(self) -> str:
        """BabyAI's own rendering of the sub-tasks (a check that our instruction text agrees)."""
        return ", then ".join(v.surface(self.level) for v in self._verifiers)

    @property
    def current_subtask(self) -> int:
        return self._current


def _render(grid, tile_size: int, agent_pos: tuple[int, int], agent_dir: int, highlight: np.ndarray) -> np.ndarray:
    """minigrid's ``Grid.render``, tile for tile from its cached ``render_tile``, without its
    per-cell ``np.array_equal`` for the agent's cell (a tenth of a rollout's time)."""
    from minigrid.core.grid import Grid

    ts = tile_size
    img = np.zeros((grid.height * ts, grid.width * ts, 3), dtype=np.uint8)
    for j in range(grid.height):
        for i in range(grid.width):
            here = (i, j) == agent_pos
            cell, seen = grid.get(i, j), highlight[i, j]
            tile = Grid.render_tile(cell, agent_dir=agent_dir if here else None, highlight=seen, tile_size=ts)
            img[j * ts : (j + 1) * ts, i * ts : (i + 1) * ts, :] = tile
    return img
