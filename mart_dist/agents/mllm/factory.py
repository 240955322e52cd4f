"""The chat client ``mllm.backend`` names."""

from __future__ import annotations

from .budget import Limiter
from .protocol import ChatClient


def make_client(cfg, budget=None) -> ChatClient:
    """``api``: an OpenAI-compatible endpoint; ``local``: a LLaVA-family checkpoint in this process.
    ``budget``: the job's :data:`~.budget.BudgetActor` (None: this client keeps its own account)."""
    limiter = Limiter(budget, cfg.max_requests) if budget is not None else None
    if cfg.backend == "local":
        from .local import LocalVlmClient

        return LocalVlmClient(cfg, limiter)
    from .openai_api import OpenAIChatClient

    return OpenAIChatClient(cfg, limiter=limiter)
