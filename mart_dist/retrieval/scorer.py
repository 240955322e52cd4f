"""q_theta: a LLaVA-family backbone with a Bradley-Terry score head (paper 3.3, appendix A.1).

``score = w . h_last + b`` where ``h_last`` is the final hidden state of the last non-pad token,
found from the attention mask (right and left padding both work). With ``model.stage1_prior``
the score is ``w . h_last + b + a * p`` with ``p`` the item's stage-1 logit (the scene encoder's
``s1 / tau``) and ``a`` a learned scalar that starts at 1: the untrained scorer ranks as stage 1
does, and Bradley-Terry training learns the correction. The backbone's language-model
head is not used, so it is not kept. LoRA (peft) goes on the language model's attention
projections; the score head, and optionally the multimodal projector, are trained in full.

A trained scorer is saved as ``adapter/`` (peft) + ``score_head.safetensors`` (+ the projector)
+ the processor + ``scorer.json`` (base model and prompt settings), and, when it sees through
stage 1 (the prior, ``model.eye: scene_encoder``), a copy of that encoder in ``scene_encoder/``
(+ ``eye_projector.safetensors``); :func:`load_scorer` needs only that directory and the base
model, not the training code. A finished training's scorer records its local paths (the base
model, ``init_from``, ``warm_start``) relative to its own folder (:func:`make_portable`), so a run
folder moved or mounted elsewhere as a whole still loads; :func:`read_meta` resolves them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import AutoModelForImageTextToText, AutoProcessor

from ..config import ScorerModelConfig
from ..errors import InputError

SCORER_FILE = "scorer.json"
HEAD_FILE = "score_head.safetensors"
PROJECTOR_FILE = "projector.safetensors"
BACKBONE_FILE = "backbone.safetensors"  # full fine-tuning only
PRIOR_FILE = "stage1_prior.json"  # model.stage1_prior: the weight a, the encoder (path, config hash)
LOCAL_PATHS = ("base_model", "model.init_from", "model.warm_start")  # scorer.json's fields that may be folders
RELATIVE = "relative_to_scorer"  # scorer.json: which of them are relative to the scorer's folder
ENCODER_DIR = "scene_encoder"  # a copy of stage 1's encoder, for the prior and the eye
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def last_token_index(attention_mask: torch.Tensor) -> torch.Tensor:
    """Index of the last 1 in each row of the mask (works for right and left padding)."""
    positions = torch.arange(1, attention_mask.shape[1] + 1, device=attention_mask.device)
    return (attention_mask.long() * positions).argmax(dim=1)


class BTScorer(nn.Module):
    def __init__(self, backbone: nn.Module, hidden_size: int, stage1_prior: bool = False, eye: nn.Module | None = None):
        super().__init__()
        self.backbone = backbone  # LlavaModel / LlavaNextModel (vision tower, projector, language model)
        self.score_head = nn.Linear(hidden_size, 1)
        nn.init.normal_(self.score_head.weight, std=1.0 / (hidden_size + 1))
        nn.init.zeros_(self.score_head.bias)
        self.prior_weight = nn.Parameter(torch.ones(())) if stage1_prior else None
        self.eye = eye  # model.eye scene_encoder: stage 1's encoder + a trained projector (retrieval/eye.py)

    def vision(self, images: list) -> dict:
        """The prompt images as the language model's inputs: the eye's tokens (``mm_encoder_outputs``)."""
        from transformers.modeling_outputs import BaseModelOutputWithPooling

        return {"mm_encoder_outputs": {"image": BaseModelOutputWithPooling(pooler_output=self.eye(images))}}

    def with_prior(self, scores: torch.Tensor, prior: torch.Tensor | None) -> torch.Tensor:
        """``scores + a * prior`` for a scorer with a stage-1 prior; ``scores`` otherwise."""
        if self.prior_weight is None:
            return scores
        if prior is None:
            raise InputError("this scorer was trained with model.stage1_prior: each item needs its stage-1 logit")
        return scores + self.prior_weight.to(scores.dtype) * prior.to(scores.device, scores.dtype)

    def forward(
        self, input_ids, attention_mask, prior: torch.Tensor | None = None, eye_images: list | None = None, **vision: Any
    ) -> torch.Tensor:
        if eye_images:
            vision = self.vision(eye_images)
        # positions count real tokens only, so left padding gives the same scores as right padding
        position_ids = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
        out = self.backbone(input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids, **vision)
        hidden = out.last_hidden_state
        last = last_token_index(attention_mask)
        pooled = hidden[torch.arange(hidden.shape[0], device=hidden.device), last]
        return self.with_prior(self.score_head(pooled.to(self.score_head.weight.dtype)).squeeze(-1), prior)

    def projector(self) -> nn.Module:
        return _inner(self.backbone).multi_modal_projector


class FusionScorer(BTScorer):
    """The Bradley-Terry scorer over frozen towers (``model.backbone: text_fusion``,
    :mod:`.fusion`): ``q = s * (w . h + b) + a * p`` with ``h`` the fusion's output, ``w, b`` zero at
    the start (the untrained scorer ranks as stage 1) and ``s`` = ``model.fusion.head_scale``."""

    def __init__(self, backbone: nn.Module, stage1_prior: bool, eye: nn.Module | None, head_scale: float):
        super().__init__(backbone, backbone.hidden_size, stage1_prior, eye)
        nn.init.zeros_(self.score_head.weight)
        self.head_scale = head_scale

    def head_scores(self, query, candidate, candidate_mask, eye_images=None) -> torch.Tensor:
        """The score without the stage-1 term (what the retriever adds the prior to)."""
        h = self.backbone(query, candidate, candidate_mask, eye_images, self.eye)
        return self.head_scale * self.score_head(h.to(self.score_head.weight.dtype)).squeeze(-1)

    def forward(self, query, candidate, candidate_mask, prior=None, eye_images=None) -> torch.Tensor:
        return self.with_prior(self.head_scores(query, candidate, candidate_mask, eye_images), prior)

    def projector(self) -> nn.Module:
        return nn.ModuleList()  # no vision-language projector: the eye's is its own


def _fusion_scorer(path: str, cfg: ScorerModelConfig, scene_encoder: Path | None) -> tuple[FusionScorer, Any]:
    """An untrained fusion scorer over the tower ``path`` names, and its featurizer."""
    from .fusion import FusionBackbone, load_featurizer

    featurizer, f = load_featurizer(path, cfg), cfg.fusion
    backbone = FusionBackbone(featurizer.tower.dim, f.dim, f.heads, f.layers)
    return FusionScorer(backbone, cfg.stage1_prior, _eye(cfg, scene_encoder, f.dim), f.head_scale), featurizer


def _inner(backbone: nn.Module) -> nn.Module:
    """The LlavaModel under a peft wrapper (or the model itself)."""
    return backbone.get_base_model() if hasattr(backbone, "get_base_model") else backbone


def load_backbone(path: str, cfg: ScorerModelConfig) -> tuple[nn.Module, Any, int]:
    """(LlavaModel without LM head, processor, hidden size) from an HF directory or hub id."""
    full = AutoModelForImageTextToText.from_pretrained(path, dtype=_DTYPES[cfg.dtype])
    expected = {"llava": "llava", "llava_next": "llava_next"}[cfg.backbone]
    if full.config.model_type != expected:
        raise InputError(f"{path}: model_type '{full.config.model_type}' but config asks for backbone '{cfg.backbone}'")
    processor = AutoProcessor.from_pretrained(path)
    return full.model, processor, full.config.text_config.hidden_size


def init_base(cfg: ScorerModelConfig) -> str | None:
    """The base model of the scorer training starts from (``warm_start`` or ``init_from``; None
    without one): the same tokenizer and architecture."""
    if cfg.warm_start is not None:
        _check_scorer_dir(cfg.warm_start, "model.warm_start", "a scorer directory of an earlier round")
        return read_meta(cfg.warm_start)["base_model"]
    if cfg.init_from is None:
        return None
    _check_scorer_dir(cfg.init_from, "model.init_from", "a pretrained scorer: pretrain-retriever's output_dir/retriever/scorer")
    meta = read_meta(cfg.init_from)
    if meta["model"]["lora"]["enabled"]:
        raise InputError(f"model.init_from: {cfg.init_from} was trained with LoRA; a pretrained scorer is a full fine-tuning")
    return meta["base_model"]


def _check_scorer_dir(path: Path, field: str, what: str) -> None:
    if not (Path(path) / SCORER_FILE).exists():
        raise FileNotFoundError(f"{field}: {Path(path) / SCORER_FILE} not found ({what})")


def read_meta(scorer_dir: str | Path) -> dict:
    """A saved scorer's ``scorer.json`` with its relative local paths resolved against its folder;
    a recorded folder that is not there is an :class:`~mart_dist.errors.InputError` naming it."""
    root = Path(scorer_dir)
    path = root / SCORER_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: no trained scorer here (run train-retriever; scorer_dir is its output_dir/scorer)")
    meta = json.loads(path.read_text())
    for key in meta.pop(RELATIVE, []):
        holder, name = _field(meta, key)
        full = (root / holder[name]).resolve()
        if not full.exists():
            raise InputError(
                f"{path}: {key} {holder[name]!r} is {full}, which does not exist (was the run folder moved in part?)"
            )
        holder[name] = str(full)
    return meta


def _field(meta: dict, key: str) -> tuple[dict, str]:
    """The dict that holds dotted ``key`` in ``meta``, and the key's last part."""
    *parents, name = key.split(".")
    for p in parents:
        meta = meta[p]
    return meta, name


def make_portable(scorer_dir: str | Path) -> None:
    """Rewrite ``scorer.json`` with its local folders (``LOCAL_PATHS``) relative to ``scorer_dir``."""
    root = Path(scorer_dir).resolve()
    meta = read_meta(root)
    relative = []
    for key in LOCAL_PATHS:
        holder, name = _field(meta, key)
        value = holder.get(name)
        if value and Path(value).is_absolute() and Path(value).exists():
            holder[name] = os.path.relpath(value, root)
            relative.append(key)
    (root / SCORER_FILE).write_text(json.dumps({**meta, RELATIVE: relative}, indent=2))


def _load_pretrained(backbone: nn.Module, head: nn.Linear, cfg: ScorerModelConfig) -> None:
    from safetensors.torch import load_file

    if cfg.init_from is not None:
        backbone.load_state_dict(load_file(Path(cfg.init_from) / BACKBONE_FILE))
        head.load_state_dict(load_file(Path(cfg.init_from) / HEAD_FILE))


def build_scorer(path: str, cfg: ScorerModelConfig, scene_encoder: Path | None = None) -> tuple[BTScorer, Any]:
    """``scene_encoder``: stage 1's encoder, for ``model.eye: scene_encoder``."""
    if cfg.backbone == "text_fusion":
        scorer, featurizer = _fusion_scorer(path, cfg, scene_encoder)
        _load_pretrained(scorer.backbone, scorer.score_head, cfg)
        if cfg.warm_start is not None:  # an earlier round's fusion and head: trained in full, as init_from's
            _load_pretrained(scorer.backbone, scorer.score_head, cfg.model_copy(update={"init_from": cfg.warm_start}))
        return _with_start(scorer, cfg), featurizer
    backbone, processor, hidden = load_backbone(path, cfg)
    head = nn.Linear(hidden, 1)
    _load_pretrained(backbone, head, cfg)
    if cfg.gradient_checkpointing:
        backbone.gradient_checkpointing_enable()
        backbone.enable_input_require_grads()
    if cfg.lora.enabled and cfg.warm_start is not None:  # continue an earlier round's adapter and head
        from peft import PeftModel
        from safetensors.torch import load_file

        backbone = PeftModel.from_pretrained(backbone, Path(cfg.warm_start) / "adapter", is_trainable=True)
        head.load_state_dict(load_file(Path(cfg.warm_start) / HEAD_FILE))
    elif cfg.lora.enabled:
        from peft import LoraConfig, get_peft_model

        lcfg = LoraConfig(
            r=cfg.lora.r, lora_alpha=cfg.lora.alpha, lora_dropout=cfg.lora.dropout, target_modules=cfg.lora.target_modules
        )
        backbone = get_peft_model(backbone, lcfg)
    else:
        for p in backbone.parameters():
            p.requires_grad_(True)
    scorer = BTScorer(backbone, hidden, cfg.stage1_prior, _eye(cfg, scene_encoder, hidden))
    if cfg.init_from is not None or cfg.warm_start is not None:
        scorer.score_head.load_state_dict(head.state_dict())
    _with_start(scorer, cfg)
    if cfg.lora.enabled:
        for p in scorer.projector().parameters():
            p.requires_grad_(cfg.train_projector)
    if not cfg.use_images:  # text-only prompts never reach the vision side: nothing to train there
        inner = _inner(scorer.backbone)
        for p in [*inner.vision_tower.parameters(), *inner.multi_modal_projector.parameters()]:
            p.requires_grad_(False)
    return scorer, processor


def _with_start(scorer: BTScorer, cfg: ScorerModelConfig) -> BTScorer:
    """An earlier round's or the pretrained scorer's weight a and eye, where training starts from one."""
    start = cfg.warm_start or cfg.init_from
    if cfg.stage1_prior and start is not None and (Path(start) / PRIOR_FILE).exists():
        _load_prior_weight(scorer, Path(start))
    if scorer.eye is not None and start is not None:
        _load_eye(scorer, Path(start))
    return scorer


def freeze_unused(scorer: BTScorer, batch: dict) -> list[str]:
    """Freeze the trainable parameters that do not reach the score (e.g. the vision tower's
    post-layernorm when LLaVA reads features from before it). DDP would otherwise wait for their
    gradients forever; freezing them is cheaper than ``find_unused_parameters``. ``batch`` is one
    encoded training batch with images, so every path the score uses is exercised."""
    scorer.zero_grad(set_to_none=True)
    scorer(**batch).sum().backward()
    unused = [n for n, p in scorer.named_parameters() if p.requires_grad and p.grad is None]
    for n, p in scorer.named_parameters():
        if n in unused:
            p.requires_grad_(False)
    scorer.zero_grad(set_to_none=True)
    return unused


def _eye(cfg: ScorerModelConfig, scene_encoder: Path | None, hidden: int) -> nn.Module | None:
    if cfg.eye != "scene_encoder":
        return None
    if scene_encoder is None:
        raise InputError("model.eye scene_encoder: the scorer's eye is stage 1's encoder; set scene_encoder")
    from .eye import SceneEye

    return SceneEye(Path(scene_encoder), hidden)


def _load_eye(scorer: BTScorer, path: Path) -> None:
    """A saved scorer's eye projector (its encoder must be the one this scorer sees with)."""
    from safetensors.torch import load_file

    from .eye import PROJECTOR_FILE

    own = json.loads((path / ENCODER_DIR / "scene_encoder.json").read_text())["config_hash"]
    if own != scorer.eye.encoder_hash:
        raise InputError(f"{path}: its eye is encoder {own}, this scorer's {scorer.eye.encoder_hash} ({scorer.eye.encoder_dir})")
    scorer.eye.projector.load_state_dict(load_file(path / PROJECTOR_FILE))


def _load_prior_weight(scorer: BTScorer, path: Path) -> None:
    with torch.no_grad():
        scorer.prior_weight.fill_(json.loads((path / PRIOR_FILE).read_text())["weight"])


def prior_meta(path: str | Path) -> dict | None:
    """A saved scorer's stage-1 prior: ``{weight, scene_encoder, encoder_hash, tau}``; None without one."""
    file = Path(path) / PRIOR_FILE
    return json.loads(file.read_text()) if file.exists() else None


def save_scorer(
    scorer: BTScorer, processor: Any, out_dir: str | Path, base_model: str, cfg: ScorerModelConfig, prior=None
) -> Path:
    """``prior``: the :class:`~mart_dist.retrieval.stage1.encoder.Stage1Prior` the scorer was trained
    with (required with ``cfg.stage1_prior``): its encoder is recorded beside the weight."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.lora.enabled:
        scorer.backbone.save_pretrained(out / "adapter")
    else:
        save_file({k: v.detach().cpu().contiguous() for k, v in scorer.backbone.state_dict().items()}, out / BACKBONE_FILE)
    save_file({k: v.detach().cpu().contiguous() for k, v in scorer.score_head.state_dict().items()}, out / HEAD_FILE)
    if cfg.train_projector:
        save_file({k: v.detach().cpu().contiguous() for k, v in scorer.projector().state_dict().items()}, out / PROJECTOR_FILE)
    if cfg.stage1_prior:
        if prior is None:
            raise ValueError("save_scorer: a scorer with model.stage1_prior is saved with its Stage1Prior")
        weight = float(scorer.prior_weight.detach())
        # the encoder is the copy saved beside the scorer: a path relative to it, so the folder can
        # move, and a cache entry on shared storage reads the same from every mount point
        meta = {"weight": weight, "scene_encoder": ENCODER_DIR, "encoder_hash": prior.encoder_hash, "tau": prior.tau}
        (out / PRIOR_FILE).write_text(json.dumps(meta, indent=2))
    encoders = {prior.encoder_hash: prior.path} if prior is not None and cfg.stage1_prior else {}
    if scorer.eye is not None:
        encoders[scorer.eye.encoder_hash] = scorer.eye.encoder_dir
    if len(encoders) > 1:
        raise ValueError(f"save_scorer: the prior and the eye see with different encoders {sorted(encoders)}")
    for encoder in encoders.values():  # stage 1 travels with the scorer: its folder is complete by itself
        _copy_encoder(Path(encoder), out / ENCODER_DIR)
    if scorer.eye is not None:
        from .eye import PROJECTOR_FILE as EYE_FILE

        save_file({k: v.detach().cpu().contiguous() for k, v in scorer.eye.projector.state_dict().items()}, out / EYE_FILE)
    processor.save_pretrained(out / "processor")
    (out / SCORER_FILE).write_text(json.dumps({"base_model": str(base_model), "model": cfg.model_dump(mode="json")}, indent=2))
    return out


def _copy_encoder(source: Path, target: Path) -> None:
    import shutil

    from .stage1.encoder import META_FILE, WEIGHTS_FILE

    if source.resolve() == target.resolve():
        return
    target.mkdir(parents=True, exist_ok=True)
    for name in (META_FILE, WEIGHTS_FILE):
        shutil.copy2(source / name, target / name)


def load_scorer(path: str | Path) -> tuple[BTScorer, Any, ScorerModelConfig]:
    """Load a saved scorer for inference (eval mode)."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = read_meta(path)
    cfg = ScorerModelConfig.model_validate(meta["model"])
    if cfg.backbone == "text_fusion":
        fusion, featurizer = _fusion_scorer(meta["base_model"], cfg, path / ENCODER_DIR)
        _load_pretrained(fusion.backbone, fusion.score_head, cfg.model_copy(update={"init_from": path}))
        _with_start(fusion, cfg.model_copy(update={"init_from": path, "warm_start": None}))
        return fusion.eval(), featurizer, cfg
    backbone, _, hidden = load_backbone(meta["base_model"], cfg)
    _load_pretrained(backbone, nn.Linear(hidden, 1), cfg)  # LoRA adapts the pretrained weights
    if cfg.lora.enabled:
        from peft import PeftModel

        backbone = PeftModel.from_pretrained(backbone, path / "adapter")
    else:
        backbone.load_state_dict(load_file(path / BACKBONE_FILE))
    scorer = BTScorer(backbone, hidden, cfg.stage1_prior, _eye(cfg, path / ENCODER_DIR, hidden))
    scorer.score_head.load_state_dict(load_file(path / HEAD_FILE))
    if cfg.stage1_prior:
        _load_prior_weight(scorer, path)
    if scorer.eye is not None:
        _load_eye(scorer, path)
    if (path / PROJECTOR_FILE).exists():
        scorer.projector().load_state_dict(load_file(path / PROJECTOR_FILE))
    processor = AutoProcessor.from_pretrained(path / "processor")
    return scorer.eval(), processor, cfg
