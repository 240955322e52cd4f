"""PNG encoding of observation images (how images are stored in the tables)."""

from __future__ import annotations

import hashlib
import io

import numpy as np
from PIL import Image


def encode_png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def image_key(image: np.ndarray) -> str:
    """The content key of an image. A read-only array cannot change, so its key is kept (by
    identity, holding the array so its id is not reused): prompts share their arrays."""
    if image.flags.writeable:
        return _content_key(image)
    hit = _KEYS.get(id(image))
    if hit is None or hit[0] is not image:
        if len(_KEYS) > 100_000:
            _KEYS.clear()
        hit = _KEYS[id(image)] = (image, _content_key(image))
    return hit[1]


_KEYS: dict[int, tuple[np.ndarray, str]] = {}


def _content_key(image: np.ndarray) -> str:
    return hashlib.blake2b(image.tobytes() + str(image.shape).encode(), digest_size=12).hexdigest()
