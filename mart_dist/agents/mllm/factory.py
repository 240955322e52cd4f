"""The chat client ``mllm.backend`` names."""

from __future__ import annotations

from .protocol import ChatClient


def make_client(cfg) -> ChatClient:
    """``api``: an OpenAI-compatible endpoint; ``local``: a LLaVA-family checkpoint in this process."""
    if cfg.backend == "local":
        from .local import LocalVlmClient

        return LocalVlmClient(cfg)
    from .openai_api import OpenAIChatClient

    return OpenAIChatClient(cfg)
