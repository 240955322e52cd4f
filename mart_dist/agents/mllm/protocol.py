"""The chat-client protocol every agent part (policy, judge, abstractor) is written against.

A client takes OpenAI-format messages (text parts and images as data URLs, built with
:mod:`.messages`) and returns the assistant's text. It counts its requests and tokens in
``usage`` and asks its :class:`~mart_dist.agents.mllm.budget.Limiter` for a slot before each
request (the job-wide ``mllm.max_requests`` and ``mllm.requests_per_s``). A failure that survives its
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
    """The job's request budget is spent."""


@dataclass
class Usage:
    requests: int = 0
    retries: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0
    errors: list[str] = field(default_factory=list)
    # per chat() call: seconds from asking to the answer (slot waits, retries and backoff included)
    call_latencies_s: list[float] = field(default_factory=list)


class ChatClient(Protocol):
    usage: Usage

    def chat(self, messages: list[dict[str, Any]]) -> str: ...
