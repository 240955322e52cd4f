"""OpenAI-format chat messages: text and images (base64 PNG data URLs), for any :class:`ChatClient`."""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from ...images import encode_png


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
