"""An MLLM over the OpenAI-compatible chat-completions API (GPT-4o, or a vLLM-served open VLM).

Images go as base64 PNG data URLs. Retries: 429, 5xx, connection errors and timeouts are retried
with exponential backoff and full jitter (``backoff_base_s * 2**attempt``, capped); anything that
survives the retries, or any other API error, is an :class:`MllmUnavailable` — an infrastructure
error for the episode, never the agent's task failure. A per-client request budget stops runaway
spending (:class:`BudgetExhausted`). The API key is read from the environment variable the config
names and never stored in configs, logs or MLflow params.
"""
from __future__ import annotations

import base64
import os
import random
import re
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..images import encode_png


class MllmUnavailable(RuntimeError):
    """The model endpoint failed after retries (or refused the request): an infrastructure error."""


class BudgetExhausted(MllmUnavailable):
    """The run's request budget is spent."""


@dataclass
class Usage:
    requests: int = 0
    retries: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0
    errors: list[str] = field(default_factory=list)


def charge(usage: Usage, cfg) -> None:
    """Count one request against the budget (``mllm.max_requests``), or refuse it."""
    if cfg.max_requests is not None and usage.requests >= cfg.max_requests:
        raise BudgetExhausted(f"request budget of {cfg.max_requests} spent (mllm.max_requests)")
    usage.requests += 1


def make_client(cfg):
    """The client ``cfg.backend`` names; both speak ``chat(messages) -> str`` with OpenAI-format messages."""
    if cfg.backend == "local":
        from .local_vlm import LocalVlmClient

        return LocalVlmClient(cfg)
    return MllmClient(cfg)


def image_part(image: np.ndarray | bytes) -> dict[str, Any]:
    """An image content part; ``image`` is an HxWx3 array or PNG bytes (as the memory stores them)."""
    png = image if isinstance(image, bytes) else encode_png(image)
    url = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
    return {"type": "image_url", "image_url": {"url": url}}


def with_detail(messages: list[dict[str, Any]], detail: str) -> list[dict[str, Any]]:
    def part(p):
        return {**p, "image_url": {**p["image_url"], "detail": detail}} if p.get("type") == "image_url" else p

    return [{**m, "content": [part(p) for p in m["content"]]} if isinstance(m["content"], list) else m for m in messages]


def user_message(text: str, images: list[np.ndarray | bytes] = ()) -> dict[str, Any]:
    return {"role": "user", "content": [{"type": "text", "text": text}, *(image_part(i) for i in images)]}


class MllmClient:
    def __init__(self, cfg, sleep: Callable[[float], None] = time.sleep, seed: int = 0):
        import openai

        key = os.environ.get(cfg.api_key_env) if cfg.api_key_env else "EMPTY"  # vLLM accepts any key
        if not key:
            raise MllmUnavailable(f"environment variable {cfg.api_key_env} (mllm.api_key_env) is not set")
        self.cfg, self.sleep, self.rng = cfg, sleep, random.Random(seed)
        self._openai = openai
        self.client = openai.OpenAI(base_url=cfg.base_url, api_key=key, timeout=cfg.timeout_s, max_retries=0)
        self.usage = Usage()

    def chat(self, messages: list[dict[str, Any]]) -> str:
        """The assistant's text for ``messages``; raises :class:`MllmUnavailable` after the retries."""
        if self.cfg.image_detail != "auto":
            messages = with_detail(messages, self.cfg.image_detail)
        o = self._openai
        retryable = (o.RateLimitError, o.InternalServerError, o.APIConnectionError, o.APITimeoutError)
        for attempt in range(self.cfg.max_retries + 1):
            charge(self.usage, self.cfg)
            start = time.monotonic()
            try:
                reply = self.client.chat.completions.create(
                    model=self.cfg.model, messages=messages, temperature=self.cfg.temperature, max_tokens=self.cfg.max_tokens
                )
            except retryable as e:
                self.usage.errors.append(f"{type(e).__name__}: {e}")
                if attempt == self.cfg.max_retries:
                    raise MllmUnavailable(f"{self.cfg.base_url}: {type(e).__name__} after {attempt + 1} attempts: {e}") from None
                self.usage.retries += 1
                self.sleep(self.rng.uniform(0, min(self.cfg.backoff_max_s, self.cfg.backoff_base_s * 2**attempt)))
                continue
            except o.APIError as e:  # 400/401/404...: retrying cannot help, and it is not the agent's doing
                raise MllmUnavailable(f"{self.cfg.base_url}: {type(e).__name__}: {e}") from None
            finally:
                self.usage.latency_s += time.monotonic() - start
            if reply.usage is not None:
                self.usage.prompt_tokens += reply.usage.prompt_tokens or 0
                self.usage.completion_tokens += reply.usage.completion_tokens or 0
            return reply.choices[0].message.content or ""
        raise AssertionError("unreachable")


_ACTION_LINE = re.compile(r"^\s*\**\s*action\s*\**\s*[:：]\s*(.+?)\s*$", re.IGNORECASE | re.MULTILINE)


def action_from_answer(answer: str) -> str | None:
    """The text after the last ``Action:`` line (markdown bold, case and trailing punctuation
    tolerated); ``None`` when the answer has none."""
    found = _ACTION_LINE.findall(answer or "")
    if not found:
        return None
    action = found[-1].strip("`*\"' ").rstrip(".!;,").strip()
    return action or None
