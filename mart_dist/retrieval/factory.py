"""Build the evaluation's retrievers by method name (models loaded once, shared by the methods)."""

from __future__ import annotations

from pathlib import Path

from ..config import EvaluateConfig, ScorerModelConfig
from ..errors import InputError
from .retrievers import (
    Abstaining,
    ClipImageEncoder,
    ColourHistogram,
    ConfidenceAbstaining,
    MartRetriever,
    OracleRetriever,
    PlainRetriever,
    RankingMemo,
    Rerank,
    Retriever,
    ScoreMemo,
    SimilarityRetriever,
)
from .scorer import read_meta
from .stage1.encoder import SceneEncoderRetriever


def scorer_meta(scorer_dir: Path) -> tuple[str, ScorerModelConfig]:
    """(base model, model config) a trained scorer was built from."""
    meta = read_meta(scorer_dir)
    return meta["base_model"], ScorerModelConfig.model_validate(meta["model"])


def build_retrievers(
    cfg: EvaluateConfig,
    methods: list[str],
    probe_sr: list[dict],
    probe_steps: dict | None = None,
    calibration: dict | None = None,
) -> dict[str, Retriever]:
    """``calibration``: MART+Abstain's :func:`abstention`, when the caller has it (else computed here)."""
    cache: dict[str, Retriever] = {}

    def get(name: str) -> Retriever:
        if name not in cache:
            cache[name] = _make(name, cfg, probe_sr, probe_steps, get, calibration)
        return cache[name]

    return {m: get(m) for m in methods}


def stage1_embedder(cfg: EvaluateConfig):
    from .stage1.encoder import load_stage1

    return load_stage1(cfg.scene_encoder, cfg.stage1_images)


def load_index(path: Path):
    from .stage1.index import MemoryIndex

    return MemoryIndex.load(path)


def abstention(cfg: EvaluateConfig, embedder) -> dict:
    """MART+Abstain's calibrated threshold on stage 1's top-1 score (:mod:`.abstention`)."""
    from .. import schemas
    from ..records import Trajectory
    from .abstention import calibrate_threshold

    memory = schemas.read_records("memory", Path(cfg.memory_dir) / "memory" / "train.parquet", Trajectory)
    sr_rows = schemas.read_table("sr", Path(cfg.abstain_calibration_dir) / "sr.parquet").to_pylist()
    return calibrate_threshold(embedder.scores, memory, sr_rows)


def _make(name: str, cfg: EvaluateConfig, probe_sr: list[dict], probe_steps, get, calibration=None) -> Retriever:
    # MART, LP and RAP score each candidate on its own: memoised per query (protocols, re-rankers)
    if name == "MART scorer":
        # a stage-1 prior reads the encoder the scorer was trained with, whatever stage 1 is here
        # (the ablation swaps stage 1's encoder, not the scorer's)
        return ScoreMemo(MartRetriever(cfg.scorer_dir, cfg.batch_size, cfg.prefix_cache))
    if name == "MART one-stage":
        return get("MART scorer")
    if name == "Scene encoder":
        if cfg.memory_index is None:
            return ScoreMemo(SceneEncoderRetriever(stage1_embedder(cfg)))
        # memoised by candidate set: the index hands each set its own shortlist
        return RankingMemo(SceneEncoderRetriever(stage1_embedder(cfg), load_index(cfg.memory_index), cfg.stage1_candidates))
    if name == "MART":
        return Rerank("MART", get("Scene encoder"), get("MART scorer"), cfg.rerank_k)
    if name == "Scene encoder + RAP":  # the same candidate set as MART's, ordered by similarity
        return Rerank("Scene encoder + RAP", get("Scene encoder"), get("RAP"), cfg.rerank_k)
    if name == "MART+Abstain":
        if cfg.abstain_calibration_dir is not None:
            threshold = (calibration or abstention(cfg, stage1_embedder(cfg)))["threshold"]
            return ConfidenceAbstaining(get("MART"), get("Scene encoder"), threshold)
        _, model_cfg = scorer_meta(cfg.scorer_dir)
        if not model_cfg.no_reference_item:
            raise InputError(f"{cfg.scorer_dir}: MART+Abstain needs a scorer trained with model.no_reference_item: true")
        return Abstaining(get("MART"), get("MART scorer").inner)
    if name == "LP":
        base, model_cfg = scorer_meta(cfg.scorer_dir)  # LP sees the same input as MART, from the same base model
        return ScoreMemo(PlainRetriever(base, model_cfg, cfg.batch_size, cfg.prefix_cache))
    if name == "RAP":
        encoder = ClipImageEncoder(cfg.rap.clip_model) if cfg.rap.image_encoder == "clip" else ColourHistogram()
        return ScoreMemo(SimilarityRetriever(cfg.rap.text_weight, cfg.rap.image_weight, encoder))
    if name == "SL":
        return Rerank("SL", get("RAP"), get("LP"), cfg.top_k)
    if name == "Sim+FTM":
        return Rerank("Sim+FTM", get("RAP"), get("MART scorer"), cfg.top_k)
    if name == "Oracle":
        return OracleRetriever(probe_sr, probe_steps)
    raise KeyError(f"no retriever named '{name}' (mart_dist.methods names the retrievers)")
