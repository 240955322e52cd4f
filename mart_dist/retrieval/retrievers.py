"""Retrievers: rank a memory for a query (current task + its first observation o_1).

* :class:`MartRetriever` — the trained Bradley-Terry scorer q_theta over the whole memory.
* :class:`PlainRetriever` (LP) — the base LLaVA's own LM head on the same input plus a Yes/No
  question; score = p(Yes) / (p(Yes) + p(No)) (paper appendix on LLaVA-Plain).
* :class:`SimilarityRetriever` (RAP) — per-modality similarity: w_text * cos(MiniLM(task),
  MiniLM(reference task)) + w_image * cos(E(o_1), E(reference's first image)), E an image
  encoder (a CLIP vision tower from real weights, or :class:`ColourHistogram`).
* :class:`Rerank` — top-k by one retriever, re-ordered by another (SL = RAP -> LP,
  Sim.+FTM = RAP -> MART).
* :class:`OracleRetriever` — the reference with the highest measured SR for the task (an upper
  bound, from probe rollouts).

A ranking is a list of (traj_id, score), best first; ties break by traj_id so it is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ..abstraction import MilestoneAbstractor
from ..errors import InputError
from ..images import decode_png, image_key
from ..records import Task, Trajectory
from .data import no_reference_prompt, query_prompt, reference_part
from .prompting import PLAIN_QUESTION, Prompt, ReferencePart, load_template
from .ranking import Ranking, ranked
from .scoring import ScoringEngine


@dataclass(frozen=True)
class Query:
    task: Task
    feedback: str  # the feedback of the first observation o_1
    image: np.ndarray | None  # o_1's image


class Retriever(Protocol):
    name: str

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking: ...


_PARTS: dict[tuple, tuple[Task, Trajectory, ReferencePart]] = {}


class _PromptScorer:
    """Shared by MART and LP: render each candidate's prompt, score them with the engine."""

    def __init__(self, engine: ScoringEngine, model_cfg, suffix: str = ""):
        self.engine, self.cfg, self.suffix = engine, model_cfg, suffix
        self.template = load_template(model_cfg.template)
        self.abstractor = MilestoneAbstractor()

    def prompts(self, query: Query, memory: list[Trajectory]) -> list[Prompt]:
        task = query.task
        settings = (self.template, self.cfg.use_images, self.cfg.max_milestone_images, id(task))
        out = []
        for traj in memory:
            # a reference's part does not depend on o_1: once per (task, reference), for MART and LP.
            # Keyed by the objects themselves (held, so their ids stay theirs): another memory
            # may reuse the same task and trajectory ids for other content
            key = (*settings, id(traj))
            hit = _PARTS.get(key)
            if hit is None or hit[0] is not task or hit[1] is not traj:
                if len(_PARTS) > 200_000:
                    _PARTS.clear()
                hit = _PARTS[key] = (task, traj, reference_part(self.template, task, traj, self.abstractor, self.cfg))
            p = query_prompt(self.template, task, query.feedback, query.image, hit[2], self.cfg)
            out.append(Prompt(p.text + self.suffix, p.images) if self.suffix else p)
        return out

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        return ranked([t.traj_id for t in memory], self.engine.scores(self.prompts(query, memory)))


class MartRetriever(_PromptScorer):
    name = "MART"

    def no_reference_score(self, query: Query) -> float:
        prompt = no_reference_prompt(self.template, query.task, query.feedback, query.image, self.cfg)
        return float(self.engine.scores([prompt])[0])

    def __init__(
        self, scorer_dir: str | Path, batch_size: int = 32, prefix_cache: bool = True, scene_encoder: str | Path | None = None
    ):
        """``scene_encoder``: where a scorer trained with ``model.stage1_prior`` finds its encoder
        (default: the path recorded at training); it must be the encoder it was trained with."""
        from .scorer import load_scorer

        scorer, processor, cfg = load_scorer(scorer_dir)
        self.scorer = scorer
        self.prior = _trained_prior(Path(scorer_dir), scene_encoder) if cfg.stage1_prior else None

        def head(h: torch.Tensor) -> torch.Tensor:
            return scorer.score_head(h.to(scorer.score_head.weight.dtype)).squeeze(-1)

        if cfg.backbone == "text_fusion":
            from .fusion import FusionEngine

            engine = FusionEngine(scorer, processor, batch_size)
        else:
            engine = ScoringEngine(scorer.backbone, head, processor, cfg.max_length, batch_size, prefix_cache, scorer.eye)
        super().__init__(engine, cfg)

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        scores = self.engine.scores(self.prompts(query, memory))
        if self.prior is not None and memory:
            logits = torch.from_numpy(self.prior.logits(query.image, memory))
            with torch.no_grad():
                scores = self.scorer.with_prior(torch.as_tensor(scores, dtype=torch.float64), logits).numpy()
        return ranked([t.traj_id for t in memory], scores)


def _trained_prior(scorer_dir: Path, scene_encoder: str | Path | None):
    """The :class:`~.stage1.encoder.Stage1Prior` a scorer was trained with, checked by config hash."""
    from .scorer import ENCODER_DIR, PRIOR_FILE, prior_meta
    from .stage1.encoder import Stage1Prior

    meta = prior_meta(scorer_dir)
    if meta is None:
        raise InputError(f"{scorer_dir / PRIOR_FILE}: missing (the scorer was trained with model.stage1_prior)")
    own = scorer_dir / ENCODER_DIR  # the copy saved with the scorer; older scorers recorded an absolute path
    prior = Stage1Prior(Path(scene_encoder or (own if own.exists() else scorer_dir / meta["scene_encoder"])))
    if prior.encoder_hash != meta["encoder_hash"]:
        raise InputError(
            f"{prior.path}: scene encoder {prior.encoder_hash}, but the scorer in {scorer_dir} was trained with "
            f"encoder {meta['encoder_hash']} ({meta['scene_encoder']}); evaluate with that encoder or retrain the scorer"
        )
    return prior


def yes_no_ids(tokenizer) -> tuple[int, int]:
    """Token ids of 'Yes' and 'No' (the first token of each, as the model would start its answer)."""
    ids = []
    for word in ("Yes", "No"):
        toks = tokenizer(word, add_special_tokens=False)["input_ids"]
        if not toks or toks[0] == tokenizer.unk_token_id:
            raise InputError(f"LLaVA-Plain: the tokenizer has no token for '{word}' (a local base model must be built with it)")
        ids.append(toks[0])
    return ids[0], ids[1]


class PlainRetriever(_PromptScorer):
    name = "LP"

    def __init__(self, base_model: str, model_cfg, batch_size: int = 32, prefix_cache: bool = True):
        if model_cfg.backbone == "text_fusion":  # the frozen text tower's own judgement, zero-shot
            from .fusion import ZeroShotEngine, load_featurizer

            super().__init__(ZeroShotEngine(load_featurizer(base_model, model_cfg)), model_cfg)
            return
        from transformers import AutoModelForImageTextToText, AutoProcessor

        from .scorer import _DTYPES

        full = AutoModelForImageTextToText.from_pretrained(base_model, dtype=_DTYPES[model_cfg.dtype]).eval()
        processor = AutoProcessor.from_pretrained(base_model)
        yes, no = yes_no_ids(processor.tokenizer)
        lm_head = full.lm_head

        def head(h: torch.Tensor) -> torch.Tensor:
            logits = lm_head(h.to(lm_head.weight.dtype))[:, [yes, no]].float()
            return torch.softmax(logits, dim=-1)[:, 0]

        engine = ScoringEngine(full.model, head, processor, model_cfg.max_length, batch_size, prefix_cache)
        super().__init__(engine, model_cfg, suffix=" " + PLAIN_QUESTION)


class ColourHistogram:
    """An honest image embedding for the embedded benchmark: an RGB histogram (8 bins per channel),
    L2-normalised. It is not CLIP; it is what exists offline for the grid-world renders."""

    name = "colour-histogram"

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        out = []
        for img in images:
            h = np.concatenate([np.histogram(img[..., c], bins=8, range=(0, 256))[0] for c in range(3)]).astype(np.float64)
            out.append(h / (np.linalg.norm(h) or 1.0))
        return np.stack(out)


class ClipImageEncoder:
    """CLIP vision tower image embeddings (e.g. openai/clip-vit-large-patch14-336) from a hub id or dir."""

    name = "clip"

    def __init__(self, path: str):
        from transformers import CLIPImageProcessor, CLIPVisionModelWithProjection

        self.model = CLIPVisionModelWithProjection.from_pretrained(path).eval()
        self.processor = CLIPImageProcessor.from_pretrained(path)

    @torch.no_grad()
    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        emb = self.model(**self.processor(images=images, return_tensors="pt")).image_embeds
        return torch.nn.functional.normalize(emb, dim=-1).double().numpy()


class SimilarityRetriever:
    name = "RAP"

    def __init__(self, text_weight: float = 0.5, image_weight: float = 0.5, image_encoder=None):
        self.text_weight, self.image_weight = text_weight, image_weight
        self.image_encoder = image_encoder or ColourHistogram()
        self._text: dict[str, np.ndarray] = {}
        self._images: dict[str, np.ndarray] = {}

    def _text_emb(self, texts: list[str]) -> np.ndarray:
        from .similarity import text_embeddings

        todo = sorted({t for t in texts if t not in self._text})
        if todo:
            self._text.update(zip(todo, text_embeddings(todo)))
        return np.stack([self._text[t] for t in texts])

    def _memory_images(self, memory: list[Trajectory]) -> np.ndarray | None:
        todo = [t for t in memory if t.traj_id not in self._images]
        if todo:
            if any(not t.steps or t.steps[0].image is None for t in todo):
                return None
            emb = self.image_encoder([decode_png(t.steps[0].image) for t in todo])
            self._images.update({t.traj_id: e for t, e in zip(todo, emb)})
        return np.stack([self._images[t.traj_id] for t in memory])

    def similarities(self, query: Query, memory: list[Trajectory]) -> np.ndarray:
        text = self._text_emb([t.instruction for t in memory]) @ self._text_emb([query.task.instruction])[0]
        if self.image_weight == 0:
            return self.text_weight * text
        mem = self._memory_images(memory)
        if query.image is None or mem is None:
            raise InputError("RAP with image_weight > 0 needs the query's o_1 image and the memory's first images")
        return self.text_weight * text + self.image_weight * (mem @ self.image_encoder([query.image])[0])

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        return ranked([t.traj_id for t in memory], self.similarities(query, memory))


class _QueryMemo:
    """What a wrapped retriever gave the current query (a new query starts afresh); :meth:`forget`
    drops it."""

    def __init__(self, inner: Retriever):
        self.inner, self.name = inner, inner.name
        self.forget()

    def _of(self, query: Query) -> dict:
        key = _query_key(query)
        if key != self._key:
            self._key, self._memo = key, {}
        return self._memo

    def forget(self) -> None:
        self._key, self._memo = None, {}


class ScoreMemo(_QueryMemo):
    """Scores of one query, kept so that another candidate set of the same query (the other
    memory protocol, a re-ranker's top-k) costs nothing. The wrapped retriever must score each
    candidate on its own (MART, LP and RAP do)."""

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        scores = self._of(query)
        todo = [t for t in memory if t.traj_id not in scores]
        if todo:
            scores.update(self.inner.rank(query, todo))
        return ranked([t.traj_id for t in memory], [scores[t.traj_id] for t in memory])


class RankingMemo(_QueryMemo):
    """Rankings of one query by candidate set, for a retriever whose ranking of a set is not made
    of per-candidate scores (stage 1 with an index: each set gets its own shortlist). MART, its
    abstention and stage 1 + RAP all start from stage 1's ranking of the same set: one computation."""

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        rankings = self._of(query)
        ids = tuple(t.traj_id for t in memory)
        if ids not in rankings:
            rankings[ids] = self.inner.rank(query, memory)
        return list(rankings[ids])


def _query_key(query: Query) -> tuple:
    return (query.task.task_id, query.feedback, image_key(query.image) if query.image is not None else None)


class Abstaining:
    """MART with abstention (beyond the paper): the "no reference" item is scored like a
    candidate, and when it outscores every candidate the agent is handed no reference
    (a ``None`` at rank 0, i.e. the plain agent's episode)."""

    name = "MART+Abstain"

    def __init__(self, mart: Retriever, scorer: MartRetriever):
        self.mart, self.scorer = mart, scorer

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        ranking = self.mart.rank(query, memory)
        none = self.scorer.no_reference_score(query)
        return [(None, none), *ranking] if not ranking or none > ranking[0][1] else ranking


class ConfidenceAbstaining:
    """Two-stage MART with abstention: no reference (a ``None`` at rank 0) when stage 1's best
    score is below a threshold calibrated on the train tasks (:mod:`.abstention`)."""

    name = "MART+Abstain"

    def __init__(self, mart: Retriever, stage1: Retriever, threshold: float):
        self.mart, self.stage1, self.threshold = mart, stage1, threshold

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        ranking = self.mart.rank(query, memory)
        best = self.stage1.rank(query, memory)[:1]
        return [(None, self.threshold), *ranking] if best and best[0][1] < self.threshold else ranking


class Rerank:
    """Top-k by ``first``, re-ordered by ``second``; the rest keep ``first``'s order below them."""

    def __init__(self, name: str, first: Retriever, second: Retriever, k: int):
        self.name, self.first, self.second, self.k = name, first, second, k

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        order = self.first.rank(query, memory)
        by_id = {t.traj_id: t for t in memory}
        top = self.second.rank(query, [by_id[i] for i, _ in order[: self.k]])
        floor = min((s for _, s in top), default=0.0)
        rest = [(i, floor - 1.0 - n) for n, (i, _) in enumerate(order[self.k :])]
        return top + rest


class OracleRetriever:
    """The best reference by measured SR (probe rollouts on these very tasks): an upper bound.
    Ties in SR (frequent with a few repeats) go to the reference with fewer mean steps."""

    name = "Oracle"

    def __init__(self, sr_rows: list[dict], mean_steps: dict[tuple[str, str], float] | None = None):
        self.sr: dict[str, dict[str, float]] = {}
        for r in sr_rows:
            if r["reference_id"] is not None and r["sr"] is not None:
                self.sr.setdefault(r["task_id"], {})[r["reference_id"]] = r["sr"]
        self.steps = mean_steps or {}

    def rank(self, query: Query, memory: list[Trajectory]) -> Ranking:
        task = query.task.task_id
        measured = self.sr.get(task, {})
        ids = [t.traj_id for t in memory if t.traj_id in measured]
        key = lambda i: (-measured[i], self.steps.get((task, i), 0.0), i)  # noqa: E731
        return [(i, measured[i]) for i in sorted(ids, key=key)]
