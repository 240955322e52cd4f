"""The evaluation's methods (paper section 4, tables 1-3): what each ranks with and hands the agent.

Every special case of a method lives in its :class:`Method` entry; the evaluation, the
retriever factory and the plots read these fields instead of comparing method names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Method:
    name: str
    # the retriever whose ranking it follows (its top-1 is handed over); None: no retrieval (the plain agent)
    ranking: str | None
    reference_form: Literal["abstraction", "full"] = "abstraction"  # full: the raw trajectory (the ablation)
    lm_head: bool = False  # scores with the base model's own LM head: untrained when the base is the local one
    role: Literal["ours", "baseline", "bound"] = "baseline"  # MART and its variants, baselines, PA/Oracle


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("PA", None, role="bound"),
        Method("LP", "LP", lm_head=True),
        Method("SL", "SL", lm_head=True),
        Method("RAP", "RAP"),
        # stage 1 alone: the scene encoder's top-1 (learned similarity, no interaction data)
        Method("Scene encoder", "Scene encoder", role="ours"),
        # two-stage without interaction: the scene encoder's top-k re-ranked by RAP's similarity
        # (the best retriever that no rollout trained: what MART's interaction must beat)
        Method("Scene encoder + RAP", "Scene encoder + RAP"),
        # two-stage: the scene encoder's top-k re-ranked by the Bradley-Terry scorer
        Method("MART", "MART", role="ours"),
        Method("MART one-stage", "MART one-stage", role="ours"),  # the paper's: the scorer over the whole memory
        Method("MART+Abstain", "MART+Abstain", role="ours"),
        Method("Sim+FTM", "Sim+FTM", role="ours"),
        # MART's pick handed over as the whole trajectory (the explorer anchors on every step of it)
        Method("MART w/o Abstraction", "MART", reference_form="full", role="ours"),
        Method("Oracle", "Oracle", role="bound"),
    )
}
NAMES = tuple(METHODS)
PROPOSED = "MART"
# MART - X, paired over tasks, in results.json's differences
COMPARED = ("RAP", "PA", "Scene encoder", "Scene encoder + RAP", "Oracle")
