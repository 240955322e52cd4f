"""AI2-THOR task files (YAML or JSON) -> :class:`~mart_dist.records.Task` records.

Format (``jobs/ai2thor_tasks.yaml`` is an example)::

    tasks:
      - id: fp1-mug-coffeemachine        # unique
        split: train                     # train | test
        scene: FloorPlan1
        type: pick_and_place             # pick_and_place | pick_clean_then_place |
                                         # pick_cool_then_place | pick_heat_then_place | navigate
        object: Mug                      # THOR objectType
        receptacle: CoffeeMachine        # THOR objectType (not for navigate)
        instruction: put a mug in the coffee machine   # optional
        subtasks:                        # optional: the default decomposition is below
          - {kind: pickup, object: Mug, instruction: pick up the mug}

Default decompositions (balanced sub-tasks, as ALFRED's): pick_and_place = pick up, put;
clean / cool / heat = pick up, clean in the sink / cool in the fridge / heat in the
microwave, put; navigate = go to the object. Sub-task kinds and their success rules live in
:func:`mart_dist.envs.ai2thor.subtask_done`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from ...errors import InputError
from ...records import Task

TYPES = ("pick_and_place", "pick_clean_then_place", "pick_cool_then_place", "pick_heat_then_place", "navigate")
KINDS = ("navigate", "pickup", "put", "clean", "cool", "heat", "open", "toggle_on", "slice")
_MIDDLE = {
    "pick_clean_then_place": ("clean", "clean the {o} in the sink"),
    "pick_cool_then_place": ("cool", "cool the {o} in the fridge"),
    "pick_heat_then_place": ("heat", "heat the {o} in the microwave"),
}


class TaskFileError(InputError):
    """A task file entry that cannot become a task (names the file, entry and field)."""


def words(object_type: str) -> str:
    """'CoffeeMachine' -> 'coffee machine'."""
    return re.sub(r"(?<=[a-z])(?=[A-Z])", " ", object_type).lower()


def default_subtasks(kind: str, obj: str, receptacle: str | None) -> list[dict]:
    o, r = words(obj), words(receptacle) if receptacle else None
    if kind == "navigate":
        return [{"kind": "navigate", "object": obj, "instruction": f"go to the {o}"}]
    subs = [{"kind": "pickup", "object": obj, "instruction": f"pick up the {o}"}]
    if kind in _MIDDLE:
        k, text = _MIDDLE[kind]
        subs.append({"kind": k, "object": obj, "instruction": text.format(o=o)})
        subs.append({"kind": "pickup", "object": obj, "instruction": f"pick up the {o} again"})
    subs.append({"kind": "put", "object": obj, "receptacle": receptacle, "instruction": f"put the {o} in the {r}"})
    return subs


def load_tasks(path: str | Path) -> list[Task]:
    path = Path(path)
    try:
        raw = json.loads(path.read_text()) if path.suffix == ".json" else yaml.safe_load(path.read_text())
    except (OSError, ValueError, yaml.YAMLError) as e:
        raise TaskFileError(f"{path}: cannot read the task file ({e})") from None
    entries = (raw or {}).get("tasks") if isinstance(raw, dict) else None
    if not isinstance(entries, list) or not entries:
        raise TaskFileError(f"{path}: field 'tasks' must be a non-empty list")
    tasks, seen = [], set()
    for i, e in enumerate(entries):
        task = _task(path, i, e)
        if task.task_id in seen:
            raise TaskFileError(f"{path}: tasks[{i}].id: duplicate id {task.task_id!r}")
        seen.add(task.task_id)
        tasks.append(task)
    return tasks


def _task(path: Path, i: int, e: dict) -> Task:
    def need(key: str, allowed=None):
        if not isinstance(e, dict) or key not in e or e[key] in (None, ""):
            raise TaskFileError(f"{path}: tasks[{i}].{key}: missing")
        if allowed is not None and e[key] not in allowed:
            raise TaskFileError(f"{path}: tasks[{i}].{key}: {e[key]!r} is not one of {list(allowed)}")
        return e[key]

    kind = need("type", TYPES)
    obj = need("object")
    receptacle = need("receptacle") if kind != "navigate" else e.get("receptacle")
    subs = e.get("subtasks") or default_subtasks(kind, obj, receptacle)
    for j, s in enumerate(subs):
        if s.get("kind") not in KINDS:
            raise TaskFileError(f"{path}: tasks[{i}].subtasks[{j}].kind: {s.get('kind')!r} is not one of {list(KINDS)}")
        if s["kind"] == "put" and not s.get("receptacle"):
            raise TaskFileError(f"{path}: tasks[{i}].subtasks[{j}].receptacle: missing for a put sub-task")
        if not s.get("instruction") or not s.get("object"):
            raise TaskFileError(f"{path}: tasks[{i}].subtasks[{j}]: needs 'object' and 'instruction'")
    instruction = e.get("instruction") or ", then ".join(s["instruction"] for s in subs)
    targets = sorted({words(obj), *([words(receptacle)] if receptacle else [])})
    spec = {"scene": need("scene"), "type": kind, "object": obj, "receptacle": receptacle, "subtasks": subs}
    return Task(
        str(need("id")),
        e.get("split", "train"),
        "ai2thor",
        spec["scene"],
        instruction,
        [s["instruction"] for s in subs],
        kind,
        targets,
        json.dumps(spec, sort_keys=True),
    )
