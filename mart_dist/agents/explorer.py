"""The reference-following explorer: the embedded default policy, no model needed.

It builds a map from what it has seen (``metadata['cells']`` and ``metadata['visible']``), walks
to the target once it has seen it, and otherwise explores the nearest frontier. A reference
changes where it explores: objects matching the current target in the reference's milestones
(their recorded positions) become hints, and the explorer heads for them before anything else.
A same-scene reference that passed the target therefore leads it straight there, one from
another scene sends it to a place where the target is not; that is what makes retrieval matter.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import ExplorerConfig
from ..envs.base import Observation
from ..envs.capabilities import Capabilities
from ..errors import InputError
from .base import Decision, Reference, Turn

_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # east, south, west, north (minigrid's order)


@dataclass(frozen=True)
class Goal:
    kind: str
    target: str
    fixed: str | None = None


def parse_instruction(text: str, caps: Capabilities) -> Goal:
    """The goal the backend's instruction grammar reads in ``text``; a text it cannot read is a
    bug (config validation keeps the explorer to backends whose grammar covers their tasks)."""
    t = text.strip().lower().rstrip(".")
    for pattern, kind in caps.instruction_grammar:
        m = pattern.match(t)
        if m:
            return Goal(kind, *m.groups())
    raise ValueError(f"the explorer cannot read the instruction {text!r} with the {caps.backend} grammar")


def _name(object_id: str) -> str:
    return object_id.rsplit(" ", 1)[0]


class ReferenceFollowingExplorer:
    name = "explorer"

    def __init__(self, settings: ExplorerConfig, caps: Capabilities):
        if caps.grid_cells is None or not caps.instruction_grammar:
            raise InputError(f"the explorer needs a grid map and an instruction grammar; backend '{caps.backend}' has neither")
        self.caps, self.cells_code = caps, caps.grid_cells
        self.scan_steps = settings.scan_steps
        self.epsilon = settings.epsilon
        self.anchor_weight = settings.anchor_weight
        self.frontier_noise = settings.frontier_noise
        self.follow_reference = settings.follow_reference
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.cells: dict[tuple[int, int], int] = {}
        self.objects: dict[str, tuple[int, int]] = {}
        self.hints: list[tuple[int, int]] | None = None
        self._hint_key: tuple | None = None
        self.extent = (0, 0)
        self.anchors: list[tuple[int, int]] = []
        self.scan = 0

    # -- the decision ---------------------------------------------------------------------
    def act(self, instruction: str, observation: Observation, history: list[Turn], reference: Reference | None) -> Decision:
        meta = observation.metadata
        self._update_map(meta)
        goal = parse_instruction(instruction, self.caps)
        pose = (meta["agent"]["x"], meta["agent"]["y"], meta["agent"]["dir"])
        carrying = meta.get("carrying")
        placing = goal.kind == "put_next" and carrying is not None and _name(carrying) == goal.target
        self._update_hints(goal.fixed if placing else goal.target, reference, instruction)
        self._spend_hints(pose)
        if self.rng.random() < self.epsilon:
            return Decision(str(self.rng.choice(["RotateLeft_90", "RotateRight_90", "MoveAhead"])), "random move")
        wanted = goal.target if goal.kind in ("pickup", "put_next") else None
        if carrying and wanted and _name(carrying) != wanted:
            return self._put_down(pose, carrying)
        if placing:
            return self._place_next_to(pose, carrying, goal.fixed)
        target_id = self._known(goal.target)
        if target_id is not None:
            return self._approach(pose, target_id, goal)
        if self.scan > 0:
            self.scan -= 1
            return Decision("RotateLeft_90", "the reference saw it here; looking around")
        return self._explore(pose)

    # -- map --------------------------------------------------------------------------------
    def _update_map(self, meta: dict) -> None:
        for x, y, code in meta.get("cells", []):
            self.cells[(x, y)] = code
        seen = {(x, y) for x, y, _ in meta.get("cells", [])}
        self.objects = {k: p for k, p in self.objects.items() if p not in seen}
        for o in meta.get("visible", []):
            self.objects[o["id"]] = (o["x"], o["y"])
        if "grid" in meta:
            self.extent = tuple(meta["grid"])

    def _known(self, name: str) -> str | None:
        for oid in sorted(self.objects):
            if _name(oid) == name:
                return oid
        return None

    def _inside(self, cell: tuple[int, int]) -> bool:
        return 0 <= cell[0] < self.extent[0] and 0 <= cell[1] < self.extent[1]

    def _passable(self, cell: tuple[int, int]) -> bool:
        c = self.cells_code
        return self.cells.get(cell) in (c.floor, c.door_open, c.door_closed)

    # -- reference hints --------------------------------------------------------------------
    def _update_hints(self, sought: str, reference: Reference | None, instruction: str) -> None:
        """Hints: where the reference's milestones saw the object sought now."""
        key = (instruction, sought, reference.traj_id if reference else None)
        if key != self._hint_key:
            self._hint_key = key
            self.hints, self.anchors, self.scan = [], [], 0
            if reference is not None and self.follow_reference:
                for m in reference.milestones:
                    for o in m.meta.get("visible", []):
                        p = (o["x"], o["y"])
                        if _name(o["id"]) == sought and p not in self.hints:
                            self.hints.append(p)

    def _spend_hints(self, pose) -> None:
        """The explorer trusts a hint until it stands next to the spot (or cannot get there):
        an agent that follows a reference walks to where the reference says, right or wrong."""
        x, y, _ = pose
        while self.hints:
            h = self.hints[0]
            if abs(h[0] - x) + abs(h[1] - y) <= 1:
                self.anchors.append(self.hints.pop(0))
                self.scan = self.scan_steps  # it should be here: look around before giving up
                continue
            if self._path((x, y), self._around(h), optimistic=True) is None:
                self.anchors.append(self.hints.pop(0))
                continue
            break

    @staticmethod
    def _around(cell) -> set[tuple[int, int]]:
        return {(cell[0] + dx, cell[1] + dy) for dx, dy in _DIRS}

    # -- movement ---------------------------------------------------------------------------
    def _path(self, start, goals: set[tuple[int, int]], optimistic: bool = False) -> list[tuple[int, int]] | None:
        """Breadth-first path over known passable cells (and unseen ones when ``optimistic``)."""
        prev = {start: None}
        todo = deque([start])
        while todo:
            cur = todo.popleft()
            if cur in goals:
                path = []
                while cur is not None:
                    path.append(cur)
                    cur = prev[cur]
                return path[::-1]
            order = list(_DIRS)
            self.rng.shuffle(order)
            for dx, dy in order:
                n = (cur[0] + dx, cur[1] + dy)
                ok = self._passable(n) or (optimistic and n not in self.cells and self._inside(n))
                if n not in prev and ok:
                    prev[n] = cur
                    todo.append(n)
        return None

    def _toward(self, pose, cell: tuple[int, int], why: str) -> Decision:
        """One action toward the adjacent ``cell``: turn to face it, open its door, or step in."""
        x, y, d = pose
        want = _DIRS.index((cell[0] - x, cell[1] - y))
        if want != d:
            return Decision("RotateRight_90" if (want - d) % 4 in (1, 2) else "RotateLeft_90", why)
        if self.cells.get(cell) == self.cells_code.door_closed:
            door = next((k for k, p in self.objects.items() if p == cell), None)
            if door:
                return Decision(f"Open {door}", why)
        return Decision("MoveAhead", why)

    def _face(self, pose, cell, act: str | None, why: str) -> Decision:
        """Stand next to ``cell``: walk to a neighbour, face it, then ``act`` (None: facing is enough)."""
        x, y, d = pose
        stands = {(cell[0] + dx, cell[1] + dy) for dx, dy in _DIRS}
        stands = {s for s in stands if self.cells.get(s) in (self.cells_code.floor, self.cells_code.door_open) or s == (x, y)}
        if (x, y) in stands:
            front = (x + _DIRS[d][0], y + _DIRS[d][1])
            if front == cell:
                # Facing is all a go-to needs (the verifier has already counted it).
                return Decision(act, why) if act else Decision("RotateLeft_90", why)
            want = _DIRS.index((cell[0] - x, cell[1] - y))
            return Decision("RotateRight_90" if (want - d) % 4 in (1, 2) else "RotateLeft_90", why)
        path = self._path((x, y), stands)
        if path is None or len(path) < 2:
            return self._explore(pose)
        return self._toward(pose, path[1], why)

    def _approach(self, pose, target_id: str, goal: Goal) -> Decision:
        pos = self.objects[target_id]
        why = f"{target_id} was seen at {pos}"
        if goal.kind in ("pickup", "put_next"):
            return self._face(pose, pos, f"Take {target_id}", why)
        if goal.kind == "open":
            is_open = self.cells.get(pos) == self.cells_code.door_open
            return self._face(pose, pos, f"{'Close' if is_open else 'Open'} {target_id}", why)
        return self._face(pose, pos, None, why)

    def _put_down(self, pose, carrying: str) -> Decision:
        x, y, d = pose
        front = (x + _DIRS[d][0], y + _DIRS[d][1])
        if self.cells.get(front) == self.cells_code.floor and front not in self.objects.values():
            return Decision(f"Put {carrying}", "hands must be free")
        return Decision("RotateLeft_90", "looking for a free cell to put down")

    def _place_next_to(self, pose, carrying: str, fixed: str) -> Decision:
        fixed_id = self._known(fixed)
        if fixed_id is None:
            return self._explore(pose)
        fx, fy = self.objects[fixed_id]
        occupied = set(self.objects.values())
        spots = [
            (fx + dx, fy + dy)
            for dx, dy in _DIRS
            if self.cells.get((fx + dx, fy + dy)) == self.cells_code.floor and (fx + dx, fy + dy) not in occupied
        ]
        x, y, d = pose
        front = (x + _DIRS[d][0], y + _DIRS[d][1])
        if front in spots:
            return Decision(f"Put {carrying} next to {fixed_id}", f"{front} is next to {fixed_id}")
        spots = [s for s in spots if s != (x, y)]
        if not spots:
            return self._explore(pose)
        spot = min(spots, key=lambda s: abs(s[0] - x) + abs(s[1] - y))
        return self._face(pose, spot, None, f"placing next to {fixed_id}")

    def _explore(self, pose) -> Decision:
        x, y, _ = pose
        if self.hints:
            h = self.hints[0]
            path = self._path((x, y), self._around(h), optimistic=True)
            return self._toward(pose, path[1], f"the reference saw the target near {h}")
        frontier = {
            c
            for c, code in self.cells.items()
            if code in (self.cells_code.floor, self.cells_code.door_open, self.cells_code.door_closed)
            and any((c[0] + dx, c[1] + dy) not in self.cells for dx, dy in _DIRS)
        }
        frontier.discard((x, y))
        if not frontier:
            return Decision("RotateLeft_90", "nothing left to explore")
        dist = self._distances((x, y))
        reachable = [c for c in frontier if c in dist]
        if not reachable:
            return Decision("RotateLeft_90", "no reachable frontier")
        # Spent hints still anchor the search: the reference said "around here", so look around here.
        score = {
            c: dist[c]
            + self.frontier_noise * self.rng.random()
            + self.anchor_weight * min((abs(c[0] - a[0]) + abs(c[1] - a[1]) for a in self.anchors), default=0)
            for c in reachable
        }
        goal = min(sorted(reachable), key=score.__getitem__)
        path = self._path((x, y), {goal})
        return self._toward(pose, path[1], "exploring the nearest unseen area")

    def _distances(self, start) -> dict[tuple[int, int], int]:
        dist = {start: 0}
        todo = deque([start])
        while todo:
            cur = todo.popleft()
            for dx, dy in _DIRS:
                n = (cur[0] + dx, cur[1] + dy)
                if n not in dist and self._passable(n):
                    dist[n] = dist[cur] + 1
                    todo.append(n)
        return dist
