"""The retriever's prompt: current task and observation first, then the reference's milestones.

A template file holds a header and, after a ``--- milestone ---`` line, the block repeated for
each milestone. Fields: ``{task}``, ``{ref_task}``, ``{feedback}``, ``{objects}`` (the object IDs
a feedback names, a compact stand-in for it; what an object ID looks like is the backend's
:class:`~mart_dist.envs.capabilities.Vocabulary`), ``{task_fused}``/``{ref_task_fused}`` (instructions with each
object name fused into one word, ``red_ball``), ``{objects_plain}`` (the IDs without their
numbers), ``{objects_words}`` (those names as plain words, ``blue ball, red ball``: what a
pretrained text encoder reads), ``{image}`` (the image placeholder), and per
milestone ``{index}``, ``{description}``, ``{kind}``, ``{actions}``. Images come in prompt order:
the current observation, then one per milestone that has an image slot left
(``max_milestone_images``); later milestones keep their text without an image.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from ..envs.capabilities import Vocabulary
from ..errors import InputError
from ..records import Milestone

TEMPLATE_DIR = Path(__file__).parent / "templates"
IMAGE_TOKEN = "<image>"
_SPLIT = "--- milestone ---"
# LLaVA-Plain's question after the scorer's input, so a generative model answers with Yes or No
PLAIN_QUESTION = "Can the reference trajectory assist in executing the current task? Answer: Yes or No. Answer:"


@dataclass(frozen=True)
class Template:
    name: str
    header: str
    milestone: str


@cache
def load_template(name_or_path: str) -> Template:
    path = Path(name_or_path)
    if not path.suffix:
        path = TEMPLATE_DIR / f"{name_or_path}.txt"
    if not path.exists():
        known = sorted(p.stem for p in TEMPLATE_DIR.glob("*.txt"))
        raise InputError(f"prompt template '{name_or_path}' not found ({path}); built-in: {known}")
    text = path.read_text()
    if _SPLIT not in text:
        raise InputError(f"{path}: a template needs a '{_SPLIT}' line before the per-milestone block")
    header, block = text.split(_SPLIT, 1)
    return Template(path.stem, header.strip(), block.strip())


@lru_cache(maxsize=65536)
def fuse(instruction: str, vocab: Vocabulary) -> str:
    """'go to the red ball, then open the grey door' -> 'go to red_ball , then open grey_door'."""
    text = instruction.lower()
    if vocab.object_name is not None:
        text = vocab.object_name.sub(lambda m: "_".join(g for g in m.groups() if g), text)
    return text.replace(",", " ,")


@lru_cache(maxsize=65536)
def objects_in(feedback: str, vocab: Vocabulary, numbered: bool = True) -> str:
    """The object IDs named in a feedback text, in order, without repeats (``red_ball_1``, or
    ``red_ball`` when not ``numbered``)."""
    ids = (m if numbered else m.rsplit(" ", 1)[0] for m in vocab.object_id.findall(feedback.lower()))
    return " ".join(dict.fromkeys(i.replace(" ", "_") for i in ids))


def object_words(feedback: str, vocab: Vocabulary) -> str:
    """The objects a feedback names, as plain words: 'blue ball, red ball, yellow door'."""
    return ", ".join(i.replace("_", " ") for i in objects_in(feedback, vocab, numbered=False).split())


@dataclass
class Prompt:
    text: str
    images: list[np.ndarray]


@dataclass(frozen=True)
class ReferencePart:
    """What a prompt says about its reference: the reference task, the milestone blocks and the
    milestone images they show. It does not depend on the query's o_1, so a retrieval renders it
    once per (task, reference) and every repeat's query reuses it."""

    ref_task: str
    milestones: str
    images: tuple[np.ndarray, ...]


def render_reference(
    template: Template,
    vocab: Vocabulary,
    ref_task: str,
    milestones: list[Milestone],
    milestone_images: list[np.ndarray | None],
    max_milestone_images: int,
) -> ReferencePart:
    images, blocks = [], []
    for i, (m, img) in enumerate(zip(milestones, milestone_images)):
        use = img is not None and len(images) < max_milestone_images
        if use:
            images.append(img)
        blocks.append(
            template.milestone.format(
                index=i,
                description=m.description,
                kind=m.kind.replace("+", " "),
                feedback=m.feedback,
                objects=objects_in(m.feedback, vocab),
                objects_plain=objects_in(m.feedback, vocab, numbered=False),
                objects_words=object_words(m.feedback, vocab),
                actions=m.actions,
                image=IMAGE_TOKEN if use else "",
            )
        )
    return ReferencePart(ref_task, "\n".join(blocks), tuple(images))


def render(
    template: Template, vocab: Vocabulary, task: str, feedback: str, image: np.ndarray | None, reference: ReferencePart
) -> Prompt:
    text = template.header.format(
        task=task,
        ref_task=reference.ref_task,
        task_fused=fuse(task, vocab),
        ref_task_fused=fuse(reference.ref_task, vocab),
        feedback=feedback,
        objects=objects_in(feedback, vocab),
        objects_plain=objects_in(feedback, vocab, numbered=False),
        objects_words=object_words(feedback, vocab),
        image=IMAGE_TOKEN if image is not None else "",
        milestones=reference.milestones,
    )
    images = [image] if image is not None else []
    return Prompt(re.sub(r"[ \t]+", " ", text), images + list(reference.images))
