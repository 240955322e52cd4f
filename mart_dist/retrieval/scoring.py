"""Scoring the M candidates of one query fast, with the same scores as the naive path.

A query's prompts share a prefix (instructions, current task, current observation) and differ
in the reference part. :class:`ScoringEngine` therefore

1. embeds every image once per engine (memory images do not depend on the query) and hands the
   features to the model through ``mm_encoder_outputs`` instead of pixels;
2. runs the longest common token prefix of the candidates once and keeps its key/value cache;
3. runs the candidates' suffixes in batches on top of a copy of that cache, with positions that
   continue the prefix, and reads the last non-pad token of each. Batches hold candidates of
   like length (a memory's references run from a few to hundreds of tokens, and with batches in
   memory order 44% of the tokens run were padding); the scores come back in prompt order.

Tokenisation is one batched call per query, and an image's content key is computed once per
array: hashing every candidate's images again on every query cost a tenth of the retrieval.

``naive_scores`` is the reference path (one candidate at a time, the training code's
``encode`` + forward); tests hold the two to 1e-4.

A head maps the last hidden state to a score: the Bradley-Terry linear head (MART), or the
language-model head's p(Yes) / (p(Yes) + p(No)) (LLaVA-Plain).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import DynamicCache
from transformers.modeling_outputs import BaseModelOutputWithPooling

from ..errors import InputError
from ..images import image_key
from .data import encode
from .prompting import IMAGE_TOKEN, Prompt

Head = Callable[[torch.Tensor], torch.Tensor]


def _inner(backbone: nn.Module) -> nn.Module:
    return backbone.get_base_model() if hasattr(backbone, "get_base_model") else backbone


class ScoringEngine:
    def __init__(
        self,
        backbone: nn.Module,
        head: Head,
        processor: Any,
        max_length: int,
        batch_size: int = 32,
        prefix_cache: bool = True,
        eye: nn.Module | None = None,
    ):
        """``eye``: a scorer's :class:`~.eye.SceneEye`, whose tokens replace the vision tower's."""
        self.backbone, self.head, self.processor, self.eye = backbone, head, processor, eye
        self.max_length, self.batch_size, self.prefix_cache = max_length, batch_size, prefix_cache
        self.model = _inner(backbone)
        self.config = self.model.config
        self.tokenizer = processor.tokenizer
        self.image_token_id = self.config.image_token_id
        self._features: dict[str, torch.Tensor] = {}
        self.stats = {"images_embedded": 0, "prefix_tokens": 0, "suffix_tokens": 0}

    # -- images ---------------------------------------------------------------------------
    def features(self, images: list[np.ndarray]) -> list[torch.Tensor]:
        """Projected vision features per image (n_tokens x hidden), computed once per image."""
        keys = [image_key(i) for i in images]
        todo = {k: img for k, img in zip(keys, images) if k not in self._features}
        if todo and self.eye is not None:
            self._features.update(zip(todo, self.eye(list(todo.values()))))
            self.stats["images_embedded"] += len(todo)
        elif todo:
            out = self.processor.image_processor(list(todo.values()), return_tensors="pt")
            kwargs = {"image_sizes": out["image_sizes"]} if "image_sizes" in out else {}
            dtype = next(self.model.parameters()).dtype
            feats = self.model.get_image_features(
                pixel_values=out["pixel_values"].to(dtype),
                vision_feature_layer=self.config.vision_feature_layer,
                vision_feature_select_strategy=self.config.vision_feature_select_strategy,
                return_dict=True,
                **kwargs,
            ).pooler_output
            for k, f in zip(todo, feats):
                self._features[k] = f.reshape(-1, f.shape[-1])
            self.stats["images_embedded"] += len(todo)
        return [self._features[k] for k in keys]

    # -- tokens ---------------------------------------------------------------------------
    def _encode(self, prompts: list[Prompt]) -> list[tuple[list[int], list[torch.Tensor]]]:
        """Token ids per prompt, each <image> expanded to its feature length (what the processor
        does), with the prompt's image features; one tokenizer call for all of them."""
        texts, feats = [], []
        for prompt in prompts:
            f = self.features(prompt.images) if prompt.images else []
            if prompt.text.count(IMAGE_TOKEN) != len(f):
                raise ValueError(f"prompt has {prompt.text.count(IMAGE_TOKEN)} image slots but {len(f)} images")
            parts = prompt.text.split(IMAGE_TOKEN)
            texts.append(parts[0] + "".join(IMAGE_TOKEN * x.shape[0] + p for x, p in zip(f, parts[1:])))
            feats.append(f)
        ids = self.tokenizer(texts, add_special_tokens=True)["input_ids"]
        longest = max(len(i) for i in ids)
        if longest > self.max_length:
            raise InputError(f"a prompt is {longest} tokens, over model.max_length={self.max_length}")
        return list(zip(ids, feats))

    def _signature(self, ids: list[int], keys: list[str]) -> list:
        """``ids`` with each image token tagged by its image: every image shares one token id, so
        two prompts with the same text but different images must not look like a common prefix."""
        out, k, left = [], -1, 0
        for i in ids:
            if i == self.image_token_id:
                if left == 0:
                    k += 1
                    left = self._features[keys[k]].shape[0]
                left -= 1
                out.append((i, keys[k]))
            else:
                out.append(i)
        return out

    def _prefix_length(self, seqs: list[list]) -> int:
        """Longest common prefix (images compared by content), leaving each candidate >= 1 token
        and not cutting an image run."""
        if not self.prefix_cache:
            return 0
        n = min(len(s) for s in seqs) - 1
        first = seqs[0]
        p = 0
        while p < n and all(s[p] == first[p] for s in seqs):
            p += 1
        while p > 0 and first[p - 1] == first[p] and isinstance(first[p], tuple):
            p -= 1  # an image split between prefix and suffix: move its whole run to the suffix
        return p

    # -- scoring --------------------------------------------------------------------------
    @torch.no_grad()
    def scores(self, prompts: list[Prompt]) -> np.ndarray:
        """Scores of one query's candidates (prompts that share their query part)."""
        if not prompts:
            return np.zeros(0)
        encoded = self._encode(prompts)
        signatures = [self._signature(ids, [image_key(i) for i in prompt.images]) for (ids, _), prompt in zip(encoded, prompts)]
        p = self._prefix_length(signatures)
        prefix_cache = self._run_prefix(encoded[0][0][:p], encoded[0][1]) if p else None
        by_length = sorted(range(len(encoded)), key=lambda i: len(encoded[i][0]))
        out = torch.empty(len(encoded))
        for start in range(0, len(by_length), self.batch_size):
            batch = by_length[start : start + self.batch_size]
            out[batch] = self._run_suffixes([encoded[i] for i in batch], p, prefix_cache).float()
        return out.numpy()

    def _images_in(self, ids: list[int], feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """The leading images whose tokens all lie in ``ids``."""
        n, used = sum(i == self.image_token_id for i in ids), []
        for f in feats:
            if n < f.shape[0]:
                break
            used.append(f)
            n -= f.shape[0]
        return used

    def _vision(self, feats: list[torch.Tensor]) -> dict:
        if not feats:
            return {}
        return {"mm_encoder_outputs": {"image": BaseModelOutputWithPooling(pooler_output=feats)}}

    def _run_prefix(self, ids: list[int], feats: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        cache = DynamicCache()
        t = torch.tensor([ids])
        self.backbone(
            input_ids=t,
            attention_mask=torch.ones_like(t),
            position_ids=torch.arange(len(ids))[None],
            cache=cache,
            use_cache=True,
            **self._vision(self._images_in(ids, feats)),
        )
        self.stats["prefix_tokens"] += len(ids)
        return [(layer.keys, layer.values) for layer in cache.layers]

    def _run_suffixes(self, chunk, p: int, prefix) -> torch.Tensor:
        pad = self.tokenizer.pad_token_id
        suffixes = [ids[p:] for ids, _ in chunk]
        width = max(len(s) for s in suffixes)
        ids = torch.full((len(chunk), width), pad, dtype=torch.long)
        mask = torch.zeros((len(chunk), width), dtype=torch.long)
        for i, s in enumerate(suffixes):
            ids[i, : len(s)] = torch.tensor(s)
            mask[i, : len(s)] = 1
        n_prefix_images = [len(self._images_in(full[:p], f)) for full, f in chunk]
        feats = [x for (_, f), k in zip(chunk, n_prefix_images) for x in f[k:]]
        position_ids = p + (mask.cumsum(-1) - 1).clamp(min=0)
        kwargs: dict = {}
        if prefix is not None:
            b = len(chunk)
            kwargs["cache"] = DynamicCache(ddp_cache_data=[(k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1)) for k, v in prefix])
            kwargs["use_cache"] = True
        full_mask = torch.cat([torch.ones((len(chunk), p), dtype=torch.long), mask], dim=1)
        out = self.backbone(input_ids=ids, attention_mask=full_mask, position_ids=position_ids, **kwargs, **self._vision(feats))
        self.stats["suffix_tokens"] += int(mask.sum())
        last = mask.sum(-1) - 1
        hidden = out.last_hidden_state[torch.arange(len(chunk)), last]
        return self.head(hidden)


@torch.no_grad()
def naive_scores(backbone: nn.Module, head: Head, processor: Any, prompts: list[Prompt], max_length: int) -> np.ndarray:
    """One candidate at a time through the training path: the reference the engine must match."""
    from .scorer import last_token_index

    out = []
    for prompt in prompts:
        batch = encode(processor, [prompt], max_length)
        mask = batch["attention_mask"]
        vision = {k: batch[k] for k in ("pixel_values", "image_sizes") if k in batch}
        position_ids = (mask.long().cumsum(-1) - 1).clamp(min=0)
        hidden = backbone(
            input_ids=batch["input_ids"], attention_mask=mask, position_ids=position_ids, **vision
        ).last_hidden_state
        out.append(head(hidden[torch.arange(1), last_token_index(mask)]))
    return torch.cat(out).float().numpy()
