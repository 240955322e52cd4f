r"""Bradley-Terry losses for the retriever (paper eq. 1), in two equivalent forms.

For a preference pair (w, l) of one task, with scores s = q_theta(task, o_1, A(tau)),

    L_wl = -log sigmoid(s_w - s_l - m_wl)  +  c * (s_w + s_l)^2,

where m_wl = margin_scale * (SR_w - SR_l) (0 by default) and c is TRL's
``center_rewards_coefficient`` (0 by default). The loss of a batch is the mean over its pairs.

*pairwise*: every pair runs the model on its two items: 2 forward passes per pair.
*listwise over unique items*: each reference of a task is scored once, and every pair of that
task takes its two scores from that vector. The loss is the same function of the same scores,
so value and gradients are identical, with forward passes per epoch = unique (task, reference)
items instead of 2 x pairs (up to C(K,2) pairs from K items).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def bt_loss(s_w: torch.Tensor, s_l: torch.Tensor, margin: torch.Tensor | None = None, center: float = 0.0) -> torch.Tensor:
    diff = s_w - s_l
    if margin is not None:
        diff = diff - margin
    loss = -F.logsigmoid(diff).mean()
    if center:
        loss = loss + center * ((s_w + s_l) ** 2).mean()
    return loss


def gather_pairs(scores: list[torch.Tensor], pairs: list[list[tuple[int, int]]]) -> tuple[torch.Tensor, torch.Tensor]:
    """(s_w, s_l) for every pair of every group, from each group's vector of unique-item scores."""
    w = torch.cat([s[[p[0] for p in ps]] for s, ps in zip(scores, pairs) if ps])
    l_ = torch.cat([s[[p[1] for p in ps]] for s, ps in zip(scores, pairs) if ps])
    return w, l_
