"""Training data for the scorer: one group per task, its references as unique items.

A group holds the task's references (each rendered once as a prompt: current task, the task's
first observation o_1 from its repeat-0 no-reference episode, the reference's abstraction for
this task with milestone images) and the task's preference pairs as index pairs into them.
Train and validation are split by scene, so validation scenes are never seen in training.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .. import schemas
from ..abstraction import MilestoneAbstractor
from ..envs.capabilities import capabilities
from ..errors import InputError
from ..images import decode_png
from ..records import Task, Trajectory
from .prompting import IMAGE_TOKEN, Prompt, ReferencePart, load_template, render, render_reference


class DataError(InputError):
    """Training data that cannot train anything (no pairs, no validation scenes, ...)."""


@dataclass
class Group:
    task_id: str
    scene_id: str
    ref_ids: list[str]
    srs: list[float]
    prompts: list[Prompt]
    pairs: list[tuple[int, int]] = field(default_factory=list)  # (chosen, rejected) item indices
    instruction: str = ""
    ref_instructions: list[str] = field(default_factory=list)
    ref_scenes: list[str] = field(default_factory=list)
    seen_target: list[bool] = field(default_factory=list)  # per item: same scene and saw a target
    targets: list[str] = field(default_factory=list)  # the task's target descriptions ("red ball")
    own: list[bool] = field(default_factory=list)  # per item: the task's own trajectory
    prior: list[float] = field(default_factory=list)  # per item: stage 1's logit (model.stage1_prior), else empty

    def margins(self) -> list[float]:
        return [self.srs[w] - self.srs[lo] for w, lo in self.pairs]

    def is_trap(self, i: int) -> bool:
        """Reference i comes from another scene but names the current target (text similarity's
        trap: its instruction mentions the same object description)."""
        if self.ref_scenes[i] in (self.scene_id, ""):
            return False
        return any(t.lower() in self.ref_instructions[i].lower() for t in self.targets)

    def trap_pairs(self) -> list[bool]:
        """Pairs of a same-scene reference against a trap reference."""
        return [
            (self.is_trap(w) and self.ref_scenes[lo] == self.scene_id)
            or (self.is_trap(lo) and self.ref_scenes[w] == self.scene_id)
            for w, lo in self.pairs
        ]


NONE_ID = "<none>"  # the item id of "no reference" in a group


def load_groups(
    memory_dir: Path,
    collect_dir: Path,
    model_cfg,
    split_seed: int,
    val_fraction: float,
    max_train_tasks: int | None = None,
    extra_dirs=(),
) -> tuple[list[Group], list[Group], dict]:
    """Train and validation groups, and o_1 per task (read and decoded once, here). With
    ``model_cfg.no_reference_item`` each group also holds the "no reference" item (its SR: the
    no-reference episodes'), paired with every reference whose SR differs (preference_pairs'
    rule). ``extra_dirs``: further collections (rounds), whose episodes join collect_dir's before
    SR and pairs are computed."""
    memory_dir, collect_dir = Path(memory_dir), Path(collect_dir)
    srs, pairs = _sr_and_pairs(collect_dir, [Path(d) for d in extra_dirs])
    if not pairs:
        raise DataError(f"{collect_dir / 'pairs.parquet'}: no preference pairs (no task's references differ in SR)")
    tasks = {t.task_id: t for t in schemas.read_records("tasks", memory_dir / "tasks" / "train.parquet", Task)}
    memory = {t.traj_id: t for t in schemas.read_records("memory", memory_dir / "memory" / "train.parquet", Trajectory)}
    starts = start_observations(collect_dir)
    by_task, none_sr = defaultdict(list), {}
    for r in srs:
        if r["sr"] is None:
            continue
        if r["reference_id"] is None:
            none_sr[r["task_id"]] = r["sr"]
        else:
            by_task[r["task_id"]].append(r)
    pairs_by_task = defaultdict(list)
    for p in pairs:
        pairs_by_task[p["task_id"]].append(p)
    template = load_template(model_cfg.template)
    abstractor = MilestoneAbstractor()
    groups = []
    for task_id in sorted(pairs_by_task):
        task = tasks[task_id]
        feedback, image = starts[task_id]
        rows = sorted(by_task[task_id], key=lambda r: r["reference_id"])
        index = {r["reference_id"]: i for i, r in enumerate(rows)}
        refs = [memory[r["reference_id"]] for r in rows]
        group = task_group(
            task,
            refs,
            [r["sr"] for r in rows],
            [reference_prompt(template, task, feedback, image, r, abstractor, model_cfg) for r in refs],
            [(index[p["chosen_id"]], index[p["rejected_id"]]) for p in pairs_by_task[task_id]],
        )
        if model_cfg.no_reference_item and task_id in none_sr:
            add_no_reference(group, none_sr[task_id], no_reference_prompt(template, task, feedback, image, model_cfg))
        groups.append(group)
    train, val = split_by_scene(groups, split_seed, val_fraction, collect_dir)
    return train[:max_train_tasks], val, starts


def task_group(task: Task, refs: list[Trajectory], srs: list[float], prompts: list[Prompt], pairs=(), seen=None) -> Group:
    """The one way a group is made: ``task`` against the memory trajectories ``refs`` (per item
    its SR and prompt; ``seen``: saw_target per item where the caller has it already)."""
    return Group(
        task.task_id,
        task.scene_id,
        [r.traj_id for r in refs],
        list(srs),
        prompts,
        list(pairs),
        task.instruction,
        [r.instruction for r in refs],
        [r.scene_id for r in refs],
        list(seen) if seen is not None else [saw_target(task, r) for r in refs],
        list(task.targets),
        [r.task_id == task.task_id for r in refs],
    )


def _sr_and_pairs(collect_dir: Path, extra_dirs: list[Path]) -> tuple[list[dict], list[dict]]:
    if not extra_dirs:
        return (
            schemas.read_table("sr", collect_dir / "sr.parquet").to_pylist(),
            schemas.read_table("pairs", collect_dir / "pairs.parquet").to_pylist(),
        )
    from ..preferences import preference_pairs, sr_table
    from ..rollout.pool import existing_episodes

    episodes = {r.episode_id: r for d in [collect_dir, *extra_dirs] for r in existing_episodes(d / "episodes")}
    srs = sr_table(episodes.values())
    return srs, preference_pairs(srs)


def training_data(cfg, prior=None) -> tuple[list[Group], list[Group], dict]:
    """(train groups, validation groups, o_1 per task) for a TrainRetrieverConfig: from the
    collection's measured SR (``data: collection``), or labelled by the generator
    (``data: generated``, pretraining only). ``prior``: the config's stage-1 prior
    (:func:`~.stage1.encoder.stage1_prior`), whose logits every item then holds."""
    o = cfg.optim
    if cfg.data == "generated":
        groups, starts = generated_groups(cfg.memory_dir, cfg.model, cfg.generated_references, o.seed)
        train, val = split_by_scene(groups, o.seed, o.val_fraction, cfg.memory_dir)
        train = train[: o.max_train_tasks]
    else:
        train, val, starts = load_groups(
            cfg.memory_dir, cfg.collect_dir, cfg.model, o.seed, o.val_fraction, o.max_train_tasks, cfg.extra_collect_dirs
        )
    if cfg.model.stage1_prior:
        if prior is None:
            raise ValueError("training_data: model.stage1_prior needs the config's prior (scene_encoder.stage1_prior)")
        add_stage1_prior(train + val, starts, _memory(Path(cfg.memory_dir)), prior)
    if o.pairs_within_stage1_top is not None:
        train = [g for g in train if within_stage1_top(g, o.pairs_within_stage1_top).pairs]
    return train, val, starts


def within_stage1_top(group: Group, k: int) -> Group:
    """Keep only the group's pairs whose two items are both among its ``k`` best by stage 1's
    logit: the candidates a re-ranker of stage 1's top-k sees. Pairs against the collection's
    random references teach what stage 1 already knows (the other homes lose) and, by the
    text they share, to prefer another home's trajectory of a similar instruction."""
    top = set(np.argsort(-np.asarray(group.prior), kind="stable")[:k].tolist())
    group.pairs = [(w, lo) for w, lo in group.pairs if w in top and lo in top]
    return group


def add_stage1_prior(groups: list[Group], starts: dict, memory: dict[str, Trajectory], prior) -> None:
    """Each item's stage-1 logit for its task's o_1 (``Group.prior``)."""
    for g in groups:
        g.prior = prior.logits(starts[g.task_id][1], [memory[i] for i in g.ref_ids]).tolist()


def _memory(memory_dir: Path) -> dict[str, Trajectory]:
    return {t.traj_id: t for t in schemas.read_records("memory", memory_dir / "memory" / "train.parquet", Trajectory)}


def generated_groups(memory_dir: Path, model_cfg, k: int, seed: int) -> tuple[list[Group], dict]:
    """Pretraining groups from a generated memory (scenes disjoint from the benchmark's): per task,
    K candidates drawn as retrieval sees the memory (plan strategy ``retrieval``), labelled by the
    generator's facts: 1 if the candidate is from the task's scene and saw one of its targets, else
    0 (the usefulness the reference-effect measurements found); o_1 is the first step of the
    task's own expert trajectory. The scorer's input is the same as in fine-tuning."""
    from ..config import PlanConfig
    from ..rollout.plan import choose_references

    memory_dir = Path(memory_dir)
    tasks = schemas.read_records("tasks", memory_dir / "tasks" / "train.parquet", Task)
    memory = schemas.read_records("memory", memory_dir / "memory" / "train.parquet", Trajectory)
    by_id, own = {t.traj_id: t for t in memory}, {t.task_id: t for t in memory}
    plan = PlanConfig(references_per_task=k, strategy="retrieval", seed=seed)
    template, abstractor = load_template(model_cfg.template), MilestoneAbstractor()
    groups, starts = [], {}
    for task in tasks:
        if task.task_id not in own:
            continue
        first = own[task.task_id].steps[0]
        starts[task.task_id] = (first.feedback, _decoded(first.image) if first.image else None)
        refs = [by_id[i] for i in choose_references(task, memory, plan)]
        seen = [saw_target(task, r) for r in refs]
        labels = [float(s) for s in seen]
        pairs = [(i, j) for i, a in enumerate(labels) for j, b in enumerate(labels) if a > b]
        if not pairs:
            continue
        feedback, image = starts[task.task_id]
        prompts = [reference_prompt(template, task, feedback, image, r, abstractor, model_cfg) for r in refs]
        groups.append(task_group(task, refs, labels, prompts, pairs, seen))
    if not groups:
        raise DataError(f"{memory_dir}: the generated memory gives no task a useful and a useless candidate")
    return groups, starts


def split_by_scene(groups: list[Group], seed: int, val_fraction: float, where) -> tuple[list[Group], list[Group]]:
    scenes = sorted({g.scene_id for g in groups})
    if len(scenes) < 2:
        raise DataError(f"{where}: pairs come from {len(scenes)} scene(s); a scene-level validation split needs 2")
    rng = np.random.default_rng(seed)
    n_val = min(len(scenes) - 1, max(1, math.ceil(val_fraction * len(scenes))))
    val_scenes = set(rng.permutation(scenes)[:n_val].tolist())
    return [g for g in groups if g.scene_id not in val_scenes], [g for g in groups if g.scene_id in val_scenes]


def deployment_groups(memory_dir: Path, starts: dict | None, val: list[Group], model_cfg, prior=None) -> list[Group]:
    """Validation as retrieval sees it: per validation task, every trajectory of the validation
    scenes' memory as a candidate (its own one included), with the collected SR where one was
    measured (NaN otherwise) and no pairs. ``starts``: o_1 per task, to render the scorer's
    prompts; None: no prompts (what a text baseline needs is the rest)."""
    memory_dir = Path(memory_dir)
    scenes = {g.scene_id for g in val}
    pool = sorted(
        (t for t in schemas.read_records("memory", memory_dir / "memory" / "train.parquet", Trajectory) if t.scene_id in scenes),
        key=lambda t: t.traj_id,
    )
    tasks = {t.task_id: t for t in schemas.read_records("tasks", memory_dir / "tasks" / "train.parquet", Task)}
    template, abstractor = load_template(model_cfg.template), MilestoneAbstractor()
    out = []
    for g in val:
        task = tasks[g.task_id]
        measured = dict(zip(g.ref_ids, g.srs))
        prompts = []
        if starts is not None:
            feedback, image = starts[g.task_id]
            prompts = [reference_prompt(template, task, feedback, image, t, abstractor, model_cfg) for t in pool]
        out.append(task_group(task, pool, [measured.get(t.traj_id, math.nan) for t in pool], prompts))
    if prior is not None:
        add_stage1_prior(out, starts, {t.traj_id: t for t in pool}, prior)
    return out


def add_no_reference(group: Group, sr: float, prompt: Prompt) -> None:
    i = len(group.prompts)
    group.pairs += [(i, j) if sr > s else (j, i) for j, s in enumerate(group.srs) if s != sr]
    group.ref_ids.append(NONE_ID)
    group.srs.append(sr)
    group.prompts.append(prompt)
    group.ref_instructions.append(NO_REFERENCE)
    group.ref_scenes.append("")
    group.seen_target.append(False)
    group.own.append(False)


def saw_target(task: Task, traj: Trajectory) -> bool:
    """The reference is from the task's scene and one of its steps saw one of the task's targets
    (object IDs are per scene, so another scene's 'red ball 1' is another ball)."""
    if traj.scene_id != task.scene_id:
        return False
    names = [t.lower() for t in task.targets]
    return any(n in step.feedback.lower() for step in traj.steps for n in names)


def start_observations(collect_dir: Path, per_repeat: bool = False) -> dict:
    """o_1 of each no-reference episode: ``{task: (feedback, image)}`` from repeat 0, or with
    ``per_repeat`` ``{(task, repeat): ...}`` (each repeat starts elsewhere)."""
    table = schemas.read_table("episodes", collect_dir / "episodes").select(
        ["task_id", "reference_id", "repeat", "feedback", "start_image", "status"]
    )
    out = {}
    for r in table.to_pylist():
        if r["reference_id"] is None and (per_repeat or r["repeat"] == 0) and r["feedback"]:
            key = (r["task_id"], r["repeat"]) if per_repeat else r["task_id"]
            out[key] = (r["feedback"][0], read_only_image(r["start_image"]) if r["start_image"] else None)
    return out


def reference_part(template, task: Task, traj: Trajectory, abstractor, cfg) -> ReferencePart:
    """The reference's side of the scorer's input for ``task`` (independent of the query's o_1)."""
    milestones = abstractor(traj, task)
    images: list = [None] * len(milestones)
    if cfg.use_images:  # decode only the images the prompt will show (the first max_milestone_images)
        slots = [i for i, m in enumerate(milestones) if traj.steps[m.step_index].image][: cfg.max_milestone_images]
        for i in slots:
            images[i] = _decoded(traj.steps[milestones[i].step_index].image)
    vocab = capabilities(task.env).vocabulary
    return render_reference(template, vocab, traj.instruction, milestones, images, cfg.max_milestone_images)


def reference_prompt(template, task: Task, feedback: str, image, traj: Trajectory, abstractor, cfg) -> Prompt:
    """The scorer's input for (current task, its o_1, one memory trajectory)."""
    return query_prompt(template, task, feedback, image, reference_part(template, task, traj, abstractor, cfg), cfg)


def query_prompt(template, task: Task, feedback: str, image, part: ReferencePart, cfg) -> Prompt:
    """The scorer's input for (current task, its o_1) with a rendered reference part."""
    vocab = capabilities(task.env).vocabulary
    return render(template, vocab, task.instruction, feedback, image if cfg.use_images else None, part)


NO_REFERENCE = "none"  # the reference task of the "no reference" item


def no_reference_prompt(template, task: Task, feedback: str, image, cfg) -> Prompt:
    """The scorer's input for handing the agent no reference (abstention): no milestones."""
    none = render_reference(template, capabilities(task.env).vocabulary, NO_REFERENCE, [], [], 0)
    return query_prompt(template, task, feedback, image, none, cfg)


def read_only_image(png: bytes) -> np.ndarray:
    """A decoded image that cannot change: prompts share it, and the scorer keys it once."""
    arr = decode_png(png)
    arr.setflags(write=False)
    return arr


_decoded = lru_cache(maxsize=4096)(read_only_image)  # memory images are decoded once


def encode(processor, prompts: list[Prompt], max_length: int, prior: list[float] | None = None, eye=None):
    """Tokenise a batch (right padding) and preprocess its images, in prompt order; ``prior``: the
    items' stage-1 logits (``Group.prior``), passed on to the scorer as ``prior``. ``eye``: the
    scorer's :class:`~.eye.SceneEye`, which takes the raw images (``eye_images``) and gives each
    image as many tokens as it has views, in place of the processor's pixels. A text_fusion
    scorer's featurizer gives the frozen towers' vectors instead of tokens (:mod:`.fusion`)."""
    from .fusion import FusionFeaturizer

    if isinstance(processor, FusionFeaturizer):
        batch = processor(prompts)
        if eye is None:
            batch.pop("eye_images", None)
    else:
        batch = _tokens(processor, prompts, max_length, eye)
    if prior:
        batch["prior"] = torch.tensor(prior, dtype=torch.float32)
    return batch


def _tokens(processor, prompts: list[Prompt], max_length: int, eye):
    images = [img for p in prompts for img in p.images]
    if eye is not None and images:
        texts = []
        for p in prompts:
            parts = p.text.split(IMAGE_TOKEN)
            texts.append(parts[0] + "".join(IMAGE_TOKEN * eye.tokens(i) + t for i, t in zip(p.images, parts[1:])))
        batch = processor.tokenizer(texts, padding=True, return_tensors="pt")
        batch["eye_images"] = images
    else:
        kwargs = {"images": images} if images else {}
        batch = processor(text=[p.text for p in prompts], padding=True, return_tensors="pt", **kwargs)
    if batch["input_ids"].shape[1] > max_length:
        raise DataError(
            f"a prompt is {batch['input_ids'].shape[1]} tokens, over model.max_length={max_length}; "
            "shorten the template or lower model.max_milestone_images"
        )
    return batch
