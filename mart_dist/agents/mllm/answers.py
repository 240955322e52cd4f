"""Reading the model's answers."""

from __future__ import annotations

import re

_ACTION_LINE = re.compile(r"^\s*\**\s*action\s*\**\s*[:：]\s*(.+?)\s*$", re.IGNORECASE | re.MULTILINE)


def action_from_answer(answer: str) -> str | None:
    """The text after the last ``Action:`` line (markdown bold, case and trailing punctuation
    tolerated); ``None`` when the answer has none."""
    found = _ACTION_LINE.findall(answer or "")
    if not found:
        return None
    action = found[-1].strip("`*\"' ").rstrip(".!;,").strip()
    return action or None
