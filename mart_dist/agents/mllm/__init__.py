"""The agent's MLLM: one chat-client protocol, an OpenAI-compatible and a local HF backend."""

from .answers import action_from_answer
from .factory import make_client
from .messages import image_part, user_message
from .protocol import BudgetExhausted, ChatClient, MllmUnavailable, Usage

__all__ = [
    "BudgetExhausted",
    "ChatClient",
    "MllmUnavailable",
    "Usage",
    "action_from_answer",
    "image_part",
    "make_client",
    "user_message",
]
