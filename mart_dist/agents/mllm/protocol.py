"""The chat-client protocol every agent part (policy, judge, abstractor) is written against.

A client takes OpenAI-format messages (text parts and images as data URLs, built with
:mod:`.messages`) and returns the assistant's text. It counts its requests and tokens in
``usage`` and charges each request against ``mllm.max_requests``. A failure that survives its
own retries is an :class:`MllmUnavailable`: an infrastructure error of the episode
(:class:`~mart_dist.errors.EndpointError`), never the agent's task failure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from ...errors import EndpointError


class MllmUnavailable(EndpointError):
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


class ChatClient(Protocol):
    usage: Usage

    def chat(self, messages: list[dict[str, Any]]) -> str: ...
