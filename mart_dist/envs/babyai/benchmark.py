"""The embedded benchmark's scenes and tasks, generated from one seed (no simulator needed here).

A scene is a fixed grid of rooms joined by closed doors, holding a dozen BabyAI objects; every
task of a scene shares that layout and differs in start room and instruction. Instructions are
drawn from a small vocabulary, so the same text ("go to the red ball") occurs in many scenes:
exactly where text similarity misleads a retriever. The target of a task is unique in its scene,
so BabyAI's verifier and the instruction agree on what counts.
"""

from __future__ import annotations

import json
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ...records import Task
from .settings import BenchmarkConfig

COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
OBJECT_TYPES = ("ball", "box", "key")
ENV_NAME = "babyai"


@dataclass(frozen=True)
class Scene:
    scene_id: str
    layout: dict  # num_rows, num_cols, room_size, doors, objects

    def rooms(self) -> list[tuple[int, int]]:
        return [(i, j) for j in range(self.layout["num_rows"]) for i in range(self.layout["num_cols"])]


def room_of(pos: tuple[int, int], room_size: int) -> tuple[int, int]:
    return (pos[0] // (room_size - 1), pos[1] // (room_size - 1))


def _interior(i: int, j: int, rs: int) -> list[tuple[int, int]]:
    x0, y0 = i * (rs - 1), j * (rs - 1)
    return [(x, y) for y in range(y0 + 1, y0 + rs - 1) for x in range(x0 + 1, x0 + rs - 1)]


def generate_scene(scene_id: str, seed: int, cfg: BenchmarkConfig) -> Scene:
    rng = np.random.default_rng(seed)
    for _ in range(100):
        layout = _try_layout(rng, cfg)
        if _all_reachable(layout):
            if cfg.room_colours:  # its own stream: the layout is the same with and without colours
                colours = np.random.default_rng([seed, 0xF100]).integers(30, 150, size=(cfg.num_rows, cfg.num_cols, 3))
                layout["floors"] = colours.tolist()
            return Scene(scene_id, layout)
    raise InputError(f"scene {scene_id}: no connected layout after 100 tries (benchmark.room_size too small?)")


def _try_layout(rng: np.random.Generator, cfg: BenchmarkConfig) -> dict:
    rs, rows, cols = cfg.room_size, cfg.num_rows, cfg.num_cols
    edges = [((i, j), (i + 1, j), 0) for j in range(rows) for i in range(cols - 1)]
    edges += [((i, j), (i, j + 1), 1) for j in range(rows - 1) for i in range(cols)]
    # A random spanning tree keeps every room reachable; extra edges give loops sometimes.
    order = rng.permutation(len(edges))
    parent = {r: r for r in [(i, j) for j in range(rows) for i in range(cols)]}

    def find(r):
        while parent[r] != r:
            r = parent[r]
        return r

    chosen = []
    for k in order:
        a, b, _ = edges[k]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            chosen.append(edges[k])
        elif rng.random() < 0.3:
            chosen.append(edges[k])
    door_colors = rng.permutation(COLORS)
    doors = []
    for n, ((i, j), _, d) in enumerate(chosen):
        x0, y0 = i * (rs - 1), j * (rs - 1)
        off = int(rng.integers(1, rs - 1))
        pos = (x0 + rs - 1, y0 + off) if d == 0 else (x0 + off, y0 + rs - 1)
        doors.append({"room": [i, j], "dir": d, "pos": list(pos), "color": str(door_colors[n % len(COLORS)])})
    near_door = {
        (p[0] + dx, p[1] + dy) for p in (tuple(d["pos"]) for d in doors) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
    }
    cells = [c for j in range(rows) for i in range(cols) for c in _interior(i, j, rs) if c not in near_door]
    if len(cells) < cfg.objects_per_scene:
        raise InputError(f"benchmark.objects_per_scene={cfg.objects_per_scene} does not fit {len(cells)} free cells")
    objects = [
        {"type": str(rng.choice(OBJECT_TYPES)), "color": str(rng.choice(COLORS)), "pos": list(cells[int(p)])}
        for p in rng.choice(len(cells), size=cfg.objects_per_scene, replace=False)
    ]
    return {"num_rows": rows, "num_cols": cols, "room_size": rs, "doors": doors, "objects": objects}


def _all_reachable(layout: dict) -> bool:
    """Every free cell and every object's neighbourhood is connected through the doors."""
    rs = layout["room_size"]
    occupied = {tuple(o["pos"]) for o in layout["objects"]}
    free = {c for j in range(layout["num_rows"]) for i in range(layout["num_cols"]) for c in _interior(i, j, rs)}
    free -= occupied
    passable = free | {tuple(d["pos"]) for d in layout["doors"]}
    start = next(iter(free))
    seen, todo = {start}, deque([start])
    while todo:
        x, y = todo.popleft()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in passable and n not in seen:
                seen.add(n)
                todo.append(n)
    if not free <= seen:
        return False
    return all(any(n in seen for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1))) for x, y in occupied)


def _name(obj: dict) -> str:
    return f"{obj['color']} {obj['type']}"


def _surface(sub: dict) -> str:
    kind = sub["kind"]
    if kind == "goto":
        return f"go to the {sub['obj'][1]} {sub['obj'][0]}"
    if kind == "pickup":
        return f"pick up the {sub['obj'][1]} {sub['obj'][0]}"
    if kind == "open":
        return f"open the {sub['obj'][1]} door"
    if kind == "put_next":
        return f"put the {sub['obj'][1]} {sub['obj'][0]} next to the {sub['fixed'][1]} {sub['fixed'][0]}"
    raise ValueError(f"unknown sub-task kind {kind!r}")


def _targets(sub: dict) -> list[str]:
    names = [f"{sub['obj'][1]} {sub['obj'][0]}"]
    if "fixed" in sub:
        names.append(f"{sub['fixed'][1]} {sub['fixed'][0]}")
    return names


class _TaskSampler:
    def __init__(self, scene: Scene, rng: np.random.Generator, cfg: BenchmarkConfig):
        self.scene, self.rng, self.cfg = scene, rng, cfg
        counts = Counter(_name(o) for o in scene.layout["objects"])
        self.unique = [o for o in scene.layout["objects"] if counts[_name(o)] == 1]
        self.rs = scene.layout["room_size"]

    def _pick_obj(self, start_room, other_room: bool, exclude=()) -> dict | None:
        pool = [
            o for o in self.unique if (room_of(tuple(o["pos"]), self.rs) != start_room) == other_room and _name(o) not in exclude
        ]
        pool = pool or [o for o in self.unique if _name(o) not in exclude]
        return pool[int(self.rng.integers(len(pool)))] if pool else None

    def _pick_door(self, start_room, other_room: bool) -> dict | None:
        doors = self.scene.layout["doors"]

        def touches(d):
            i, j = d["room"]
            nb = (i + 1, j) if d["dir"] == 0 else (i, j + 1)
            return start_room in ((i, j), nb)

        counts = Counter(d["color"] for d in doors)
        doors = [d for d in doors if counts[d["color"]] == 1]  # the instruction must name one door
        pool = [d for d in doors if touches(d) != other_room] or doors
        return pool[int(self.rng.integers(len(pool)))] if pool else None

    def subtask(self, kind: str, start_room, exclude=()) -> dict | None:
        other = bool(self.rng.random() < self.cfg.p_other_room)
        if kind == "open":
            d = self._pick_door(start_room, other)
            return {"kind": "open", "obj": ["door", d["color"]]} if d else None
        obj = self._pick_obj(start_room, other, exclude)
        if obj is None:
            return None
        sub = {"kind": kind, "obj": [obj["type"], obj["color"]]}
        if kind == "put_next":
            fixed = self._pick_obj(start_room, bool(self.rng.random() < 0.5), exclude=(*exclude, _name(obj)))
            if fixed is None or _adjacent(obj["pos"], fixed["pos"]):
                return None
            sub["fixed"] = [fixed["type"], fixed["color"]]
        return sub

    def task(self, family: str, start_room) -> list[dict] | None:
        if family != "sequence":
            sub = self.subtask(family, start_room)
            return [sub] if sub else None
        n = int(self.rng.integers(2, 4))
        # At most one pickup per sequence: BabyAI's bot cannot put-next while carrying.
        kinds = list(self.rng.choice(["goto", "open", "pickup"], size=n, p=[0.5, 0.25, 0.25]))
        while kinds.count("pickup") > 1:
            kinds[kinds.index("pickup")] = "goto"
        subs, used = [], []
        for k in kinds:
            sub = self.subtask(str(k), start_room, exclude=used)
            if sub is None:
                return None
            if sub["kind"] != "open":
                used.append(f"{sub['obj'][1]} {sub['obj'][0]}")
            if subs and _surface(subs[-1]) == _surface(sub):
                return None
            subs.append(sub)
        return subs


def _adjacent(a, b) -> bool:
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1


def generate_benchmark(cfg: BenchmarkConfig) -> dict[str, list[Task]]:
    """Train and test tasks on disjoint scenes; deterministic in ``cfg`` (and only in it)."""
    return {split: [t for scene in scene_tasks(cfg, split) for t in scene] for split in ("train", "test")}


def scene_tasks(cfg: BenchmarkConfig, split: str) -> Iterator[list[Task]]:
    """The tasks of ``split``, one scene's list at a time (a benchmark too large to hold at once)."""
    train_seq, test_seq = np.random.SeedSequence([cfg.seed, 0xBAB1]).spawn(2)
    seq, n = (train_seq, cfg.train_scenes) if split == "train" else (test_seq, cfg.test_scenes)
    for k, child in enumerate(seq.spawn(n)):
        scene_seed, task_seed = (int(s.generate_state(1)[0]) for s in child.spawn(2))
        scene = generate_scene(f"{split}-scene{k:04d}", scene_seed, cfg)
        yield _scene_tasks(scene, split, np.random.default_rng(task_seed), cfg)


def _scene_tasks(scene: Scene, split: str, rng: np.random.Generator, cfg: BenchmarkConfig) -> list[Task]:
    names = list(cfg.families.model_dump())
    weights = np.array([cfg.families.model_dump()[n] for n in names], dtype=float)
    sampler = _TaskSampler(scene, rng, cfg)
    rooms = scene.rooms()
    tasks, seen = [], set()
    for _ in range(cfg.tasks_per_scene * 20):
        if len(tasks) == cfg.tasks_per_scene:
            break
        family = names[int(rng.choice(len(names), p=weights / weights.sum()))]
        start_room = rooms[int(rng.integers(len(rooms)))]
        subs = sampler.task(family, start_room)
        if not subs:
            continue
        instruction = ", then ".join(_surface(s) for s in subs)
        if instruction in seen:
            continue
        seen.add(instruction)
        spec = dict(scene.layout, start_room=list(start_room), subtasks=subs)
        tasks.append(
            Task(
                task_id=f"{scene.scene_id}-task{len(tasks):02d}",
                split=split,
                env=ENV_NAME,
                scene_id=scene.scene_id,
                instruction=instruction,
                subtasks=[_surface(s) for s in subs],
                family=family,
                targets=sorted({t for s in subs for t in _targets(s)}),
                spec=json.dumps(spec, sort_keys=True),
            )
        )
    return tasks


def instruction_overlap(instructions: list[str], scene_ids: list[str]) -> float:
    """Fraction of tasks (an instruction and its scene each) whose instruction text also occurs in
    another scene of the same lists."""
    scenes_of: dict[str, set[str]] = {}
    for instruction, scene in zip(instructions, scene_ids):
        scenes_of.setdefault(instruction, set()).add(scene)
    return float(np.mean([len(scenes_of[i]) > 1 for i in instructions])) if instructions else 0.0
