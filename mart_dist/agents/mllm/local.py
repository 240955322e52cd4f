"""The agent's MLLM as a local HF transformers model (``mllm.backend: local``), for GPU nodes
without an API: a LLaVA-family checkpoint (e.g. a local copy of llava-hf/llava-v1.6-mistral-7b-hf)
loaded from ``mllm.model_path``, prompted through its processor's chat template.

It speaks the same ``chat(messages) -> str`` as :class:`~mart_dist.agents.mllm.openai_api.OpenAIChatClient`
(OpenAI-format messages, images as data URLs), so the policy, the judge and the abstraction use
the same prompts with either. Greedy decoding at temperature 0, sampling otherwise; at most
``max_tokens`` new tokens. A failure inside generation (out of memory, a broken checkpoint) is
an :class:`~mart_dist.agents.mllm.protocol.MllmUnavailable`: an infrastructure error, not the agent's.
"""

from __future__ import annotations

import base64
import io
import time
from pathlib import Path
from typing import Any

from ...errors import InputError
from .budget import Limiter
from .protocol import MllmUnavailable, Usage


def hf_conversation(messages: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list]:
    """OpenAI-format messages -> (the chat-template conversation, the PIL images in order)."""
    from PIL import Image

    conversation, images = [], []
    for m in messages:
        content = m["content"] if isinstance(m["content"], list) else [{"type": "text", "text": m["content"]}]
        parts = []
        for part in content:
            if part["type"] == "text":
                parts.append({"type": "text", "text": part["text"]})
                continue
            url = part["image_url"]["url"]
            if not url.startswith("data:image/"):
                raise ValueError(f"the local backend takes inline data-URL images only, got {url[:40]!r}")
            images.append(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))
            parts.append({"type": "image"})
        conversation.append({"role": m["role"], "content": parts})
    return conversation, images


class LocalVlmClient:
    def __init__(self, cfg, limiter: Limiter | None = None):
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        path = Path(cfg.model_path)
        if not (path / "config.json").exists():
            raise InputError(f"mllm.model_path {str(path)!r}: no HF model directory there (config.json missing)")
        self.cfg, self.usage, self.limiter = cfg, Usage(), limiter or Limiter.local(cfg)
        self.device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
        dtype = (
            getattr(torch, cfg.dtype)
            if cfg.dtype != "auto"
            else (torch.bfloat16 if self.device.startswith("cuda") else torch.float32)
        )
        self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
        if not getattr(self.processor, "chat_template", None):
            raise InputError(f"mllm.model_path {str(path)!r}: its processor has no chat template to format the prompts with")
        self.model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True, dtype=dtype).to(self.device).eval()
        self._torch = torch

    def chat(self, messages: list[dict[str, Any]]) -> str:
        self.limiter.acquire()
        self.usage.requests += 1
        conversation, images = hf_conversation(messages)
        start = time.monotonic()
        try:
            text = self.processor.apply_chat_template(conversation, add_generation_prompt=True)
            inputs = self.processor(images=images or None, text=text, return_tensors="pt").to(self.device)
            sampling = (
                {"do_sample": True, "temperature": self.cfg.temperature} if self.cfg.temperature > 0 else {"do_sample": False}
            )
            with self._torch.inference_mode():
                out = self.model.generate(**inputs, max_new_tokens=self.cfg.max_tokens, **sampling)
        except (RuntimeError, ValueError) as e:  # OOM, device or checkpoint trouble: not the agent's doing
            raise MllmUnavailable(f"local model {self.cfg.model_path}: {type(e).__name__}: {e}") from None
        finally:
            self.usage.latency_s += time.monotonic() - start
            self.usage.call_latencies_s.append(time.monotonic() - start)
        prompt_len = inputs["input_ids"].shape[1]
        new = out[0, prompt_len:]
        self.usage.prompt_tokens += int(prompt_len)
        self.usage.completion_tokens += int(new.numel())
        return self.processor.decode(new, skip_special_tokens=True)
