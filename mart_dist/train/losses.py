r"""Bradley-Terry losses for the retriever (paper eq. 1), in two equivalent forms.

For a preference pair (w, l) of one task, with scores s = q_theta(task, o_1, A(tau)),

    L_wl = -log sigmoid(s_w - s_l - m_wl)  +  c * (s_w + s_l)^2,

where m_wl = margin_scale * (SR_w - SR_l) (0 by default) and c is TRL's
``center_rewards_coefficient`` (0 by default).

An epoch optimises the mean over all its N pairs, L = (1/N) sum_wl L_wl, whatever the batch
and rank sizes: with S steps per epoch and W ranks, each rank's step backpropagates
(S * W / N) * sum over its pairs, and DDP's gradient average over the W ranks makes the step's
gradient (S / N) * sum over the step's pairs on all ranks; the S steps sum to S * grad L.
(A plain per-batch mean would weigh a pair of a task with few pairs more than one of a task
with many, and DDP's average of per-rank means would do the same across ranks.)

*pairwise*: every pair runs the model on its two items: 2 forward passes per pair.
*listwise over unique items*: each reference of a task is scored once, and every pair of that
task takes its two scores from that vector. The loss is the same function of the same scores,
so value and gradients are identical, with forward passes per epoch = unique (task, reference)
items instead of 2 x pairs (up to C(K,2) pairs from K items).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bt_loss(
    s_w: torch.Tensor, s_l: torch.Tensor, margin: torch.Tensor | None = None, center: float = 0.0, reduction: str = "mean"
) -> torch.Tensor:
    diff = s_w - s_l
    if margin is not None:
        diff = diff - margin
    per_pair = -F.logsigmoid(diff)
    if center:
        per_pair = per_pair + center * (s_w + s_l) ** 2
    return per_pair.sum() if reduction == "sum" else per_pair.mean()


def gather_pairs(scores: list[torch.Tensor], pairs: list[list[tuple[int, int]]]) -> tuple[torch.Tensor, torch.Tensor]:
    """(s_w, s_l) for every pair of every group, from each group's vector of unique-item scores."""
    w = torch.cat([s[[p[0] for p in ps]] for s, ps in zip(scores, pairs) if ps])
    l_ = torch.cat([s[[p[1] for p in ps]] for s, ps in zip(scores, pairs) if ps])
    return w, l_
