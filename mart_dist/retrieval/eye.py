"""The scorer's eye from stage 1 (``model.eye: scene_encoder``): LLaVA's recipe with our own vision encoder.

LLaVA is a pretrained vision encoder, a projector and a language model. The local scorer's own
vision tower is a random, frozen 32-px ViT that sees nothing of a home; the pretrained vision
encoder here is the scene encoder. :class:`SceneEye` cuts each prompt image into the encoder's
views (a panorama o_1: 4; a milestone's egocentric image: 1), embeds each view with the frozen
encoder (one unit vector per view, what stage 1's late interaction compares) and maps each vector
through a trained projector (Linear-GELU-Linear, LLaVA's) to one token of the language model.
The features reach the model as ``mm_encoder_outputs``, in place of the vision tower's, in
training and in the scoring engine alike. The 7B path keeps its CLIP tower (``eye: vision_tower``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from .stage1.encoder import load_encoder, split_views

PROJECTOR_FILE = "eye_projector.safetensors"


class SceneEye(nn.Module):
    def __init__(self, encoder_dir: Path, hidden: int):
        super().__init__()
        self.encoder_dir = Path(encoder_dir)
        encoder, meta = load_encoder(self.encoder_dir)
        self.encoder_hash = meta["config_hash"]
        self.encoder = encoder.requires_grad_(False)
        self.view_px = encoder.shape.view_px
        dim = encoder.shape.dim
        self.projector = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))

    def train(self, mode: bool = True):
        super().train(mode)
        self.encoder.eval()  # frozen, batch norm included: the views stay embedded as stage 1 embeds them
        return self

    def tokens(self, image: np.ndarray) -> int:
        """Tokens the image becomes (one per encoder vector: per view, or per region of a view)."""
        return (image.shape[0] // self.view_px) * (image.shape[1] // self.view_px) * self.encoder.per_view

    def forward(self, images: list[np.ndarray]) -> list[torch.Tensor]:
        """Per image, its (views x hidden) tokens; the encoder runs once over all the views."""
        views = [split_views(img, self.view_px) for img in images]
        flat = torch.from_numpy(np.ascontiguousarray(np.stack([v for vs in views for v in vs])))
        with torch.no_grad():
            embedded = self.encoder(flat)
        dtype = self.projector[0].weight.dtype
        return list(self.projector(embedded.to(dtype)).split([len(v) * self.encoder.per_view for v in views]))
