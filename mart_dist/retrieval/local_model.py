"""A small LLaVA-family model built from configs in code (random init), for laptops and CI.

The tokenizer is trained here with ``tokenizers`` on the benchmark's own texts; the image
processor matches the tiny vision tower. Everything is saved as a normal HF model directory
(config, weights, tokenizer, processor), so downstream code loads it like any checkpoint, the
same way it loads ``llava-hf/llava-v1.6-mistral-7b-hf``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import (
    CLIPImageProcessor,
    CLIPVisionConfig,
    LlamaConfig,
    LlavaConfig,
    LlavaForConditionalGeneration,
    LlavaNextConfig,
    LlavaNextForConditionalGeneration,
    LlavaNextImageProcessor,
    LlavaNextProcessor,
    LlavaProcessor,
    PreTrainedTokenizerFast,
)

from ..config import LocalModelConfig
from .prompting import IMAGE_TOKEN

SPECIALS = ["<pad>", "<unk>", "<s>", "</s>", IMAGE_TOKEN]
# A plain chat template, so the tiny model also serves as the agent's local VLM (mllm.backend: local).
CHAT_TEMPLATE = (
    "{% for m in messages %}{{ m['role'] }} :{% for c in m['content'] %}{% if c['type'] == 'image' %} "
    + IMAGE_TOKEN
    + "{% else %} {{ c['text'] }}{% endif %}{% endfor %}\n{% endfor %}{% if add_generation_prompt %}assistant :{% endif %}"
)


def train_tokenizer(texts: Iterable[str], min_frequency: int = 1) -> PreTrainedTokenizerFast:
    """Word-level tokenizer over the benchmark's vocabulary (words, fused object IDs, punctuation)."""
    tok = Tokenizer(models.WordLevel(unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()  # the vocabulary is lower case: 'MoveAhead' must not become <unk>
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    # no progress bar: the Rust trainer writes to the terminal directly, past the quiet logs
    trainer = trainers.WordLevelTrainer(special_tokens=SPECIALS, min_frequency=min_frequency, show_progress=False)
    tok.train_from_iterator((t.lower() for t in texts), trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<s>",
        eos_token="</s>",
        extra_special_tokens={"image_token": IMAGE_TOKEN},
        do_lower_case=True,
    )
    fast.padding_side = "right"
    return fast


def build_local_model(out_dir: str | Path, texts: Iterable[str], cfg: LocalModelConfig, backbone: str = "llava") -> Path:
    """Build, randomly initialise and save a tiny ``backbone`` ('llava' | 'llava_next') to ``out_dir``."""
    import torch

    out = Path(out_dir)
    tok = train_tokenizer(texts)
    torch.manual_seed(cfg.seed)
    vision = CLIPVisionConfig(
        hidden_size=cfg.vision_hidden,
        intermediate_size=2 * cfg.vision_hidden,
        num_hidden_layers=cfg.vision_layers,
        num_attention_heads=cfg.vision_heads,
        image_size=cfg.image_size,
        patch_size=cfg.patch_size,
    )
    text = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=cfg.hidden,
        intermediate_size=cfg.intermediate,
        num_hidden_layers=cfg.layers,
        num_attention_heads=cfg.heads,
        num_key_value_heads=cfg.heads,
        max_position_embeddings=cfg.max_positions,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    image_token_id = tok.convert_tokens_to_ids(IMAGE_TOKEN)
    patches = (cfg.image_size // cfg.patch_size) ** 2
    common = dict(
        vision_config=vision,
        text_config=text,
        image_token_index=image_token_id,
        vision_feature_select_strategy="default",
        vision_feature_layer=-1,
    )
    size = {"shortest_edge": cfg.image_size}
    crop = {"height": cfg.image_size, "width": cfg.image_size}
    if backbone == "llava":
        model = LlavaForConditionalGeneration(LlavaConfig(image_seq_length=patches, **common))
        image_processor, processor_cls = CLIPImageProcessor(size=size, crop_size=crop), LlavaProcessor
    elif backbone == "llava_next":
        s = cfg.image_size
        pinpoints = [[s, s], [s, 2 * s], [2 * s, s]]
        model = LlavaNextForConditionalGeneration(LlavaNextConfig(image_grid_pinpoints=pinpoints, **common))
        image_processor = LlavaNextImageProcessor(size=size, crop_size=crop, image_grid_pinpoints=pinpoints)
        processor_cls = LlavaNextProcessor
    else:
        raise ValueError(f"unknown local backbone '{backbone}' (llava | llava_next)")
    processor = processor_cls(
        image_processor=image_processor,
        tokenizer=tok,
        patch_size=cfg.patch_size,
        vision_feature_select_strategy="default",
        image_token=IMAGE_TOKEN,
        num_additional_image_tokens=1,
    )
    processor.chat_template = CHAT_TEMPLATE
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out
