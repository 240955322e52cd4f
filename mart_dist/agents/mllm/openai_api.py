"""An MLLM over the OpenAI-compatible chat-completions API (GPT-4o, or a vLLM-served open VLM).

Images go as base64 PNG data URLs. Retries: 429, 5xx, connection errors and timeouts are retried
with exponential backoff and full jitter (``backoff_base_s * 2**attempt``, capped); a 429's
``Retry-After`` (or OpenAI's ``retry-after-ms``) is waited out at least, and pauses every client of
the job. Anything that survives the retries, or any other API error, is an
:class:`MllmUnavailable`, an infrastructure error for the episode, never the agent's task failure.
Every attempt takes a slot from the job-wide budget and rate limit (:mod:`.budget`); a spent
budget is :class:`BudgetExhausted`. The API key is read from the environment variable the config
names and never stored in configs, logs or MLflow params.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable
from typing import Any

from .budget import Limiter
from .messages import with_detail
from .protocol import MllmUnavailable, Usage


def retry_after_s(error) -> float | None:
    """The wait a rate-limit reply asks for: ``retry-after-ms``, or ``Retry-After`` in seconds or
    as an HTTP date; None when it names none."""
    headers = getattr(getattr(error, "response", None), "headers", None) or {}
    try:
        if headers.get("retry-after-ms"):
            return max(0.0, float(headers["retry-after-ms"]) / 1000)
        value = headers.get("retry-after")
        if value is None:
            return None
        try:
            return max(0.0, float(value))
        except ValueError:
            from email.utils import parsedate_to_datetime

            return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):  # a header that names no time: fall back to the backoff
        return None


class OpenAIChatClient:
    def __init__(self, cfg, sleep: Callable[[float], None] = time.sleep, seed: int = 0, limiter: Limiter | None = None):
        import openai

        key = os.environ.get(cfg.api_key_env) if cfg.api_key_env else "EMPTY"  # vLLM accepts any key
        if not key:
            raise MllmUnavailable(f"environment variable {cfg.api_key_env} (mllm.api_key_env) is not set")
        self.cfg, self.sleep, self.rng = cfg, sleep, random.Random(seed)
        self.limiter = limiter or Limiter.local(cfg, sleep)
        self._openai = openai
        self.client = openai.OpenAI(base_url=cfg.base_url, api_key=key, timeout=cfg.timeout_s, max_retries=0)
        self.usage = Usage()

    def chat(self, messages: list[dict[str, Any]]) -> str:
        """The assistant's text for ``messages``; raises :class:`MllmUnavailable` after the retries."""
        if self.cfg.image_detail != "auto":
            messages = with_detail(messages, self.cfg.image_detail)
        asked = time.monotonic()
        text = self._send(messages)
        self.usage.call_latencies_s.append(time.monotonic() - asked)
        return text

    def _send(self, messages: list[dict[str, Any]]) -> str:
        o = self._openai
        retryable = (o.RateLimitError, o.InternalServerError, o.APIConnectionError, o.APITimeoutError)
        for attempt in range(self.cfg.max_retries + 1):
            self.limiter.acquire()
            self.usage.requests += 1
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
                wait = self.rng.uniform(0, min(self.cfg.backoff_max_s, self.cfg.backoff_base_s * 2**attempt))
                asked = retry_after_s(e) if isinstance(e, o.RateLimitError) else None
                if asked is not None:  # the endpoint's own word: every client of the job waits it out
                    self.limiter.pause(asked)
                    wait = max(wait, asked)
                self.sleep(wait)
                continue
            except o.APIError as e:  # 400/401/404...: retrying cannot help, and it is not the agent's doing
                raise MllmUnavailable(f"{self.cfg.base_url}: {type(e).__name__}: {e}") from None
            except ValueError as e:  # a body that is not JSON, or not UTF-8 (a broken proxy or server)
                raise MllmUnavailable(f"{self.cfg.base_url}: the reply is not a chat completion: {type(e).__name__}") from None
            finally:
                self.usage.latency_s += time.monotonic() - start
            return self._text(reply)
        raise AssertionError("unreachable")

    def _text(self, reply) -> str:
        """The answer's text; a reply of another shape is the endpoint's fault, not the agent's."""
        try:
            usage, content = reply.usage, reply.choices[0].message.content
            if usage is not None:
                self.usage.prompt_tokens += int(usage.prompt_tokens or 0)
                self.usage.completion_tokens += int(usage.completion_tokens or 0)
        except (AttributeError, IndexError, KeyError, TypeError, ValueError) as e:
            raise MllmUnavailable(f"{self.cfg.base_url}: the reply is not a chat completion: {type(e).__name__}: {e}") from None
        if content is not None and not isinstance(content, str):
            raise MllmUnavailable(f"{self.cfg.base_url}: the reply's content is a {type(content).__name__}, not text")
        return content or ""
