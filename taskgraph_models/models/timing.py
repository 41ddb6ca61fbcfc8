"""When the current segment ends: the training takes' segment durations as a hazard.

Shared by the timing floor (``training.floors``, ``timing_hold``) and the decoder's timing prior
(``DecoderConfig.timing_prior``), so that the prior starts as the floor's own rule.

``survival`` (A, D + 2) holds, per action, how many training segments last more than d frames
(d = 0..D + 1; its last column is 0). A hand's current segment of action a, e frames old, has
ended by t + s with probability P(D <= e + s | D > e) = (S[a, e] - S[a, e + s]) / S[a, e]; an
age no training segment reached counts as ended (probability 1).
"""

from __future__ import annotations

import torch
from torch import Tensor


def elapsed_frames(batch: dict[str, Tensor]) -> Tensor:
    """(B, 2): frames since each hand's current segment began (its last ``past_start``)."""
    return (batch["t"][:, None] - batch["past_start"][..., -1]).clamp_min(0)


def ended_probability(survival: Tensor, action: Tensor, elapsed: Tensor, ahead: Tensor) -> Tensor:
    """P(the current segment has ended by ``ahead`` frames from now) (B, 2, P) for ``action``
    (B, 2, clamped to labelled ids by the caller), ``elapsed`` (B, 2) frames old, ``ahead`` (P,)
    frames."""
    last = survival.shape[1] - 1
    alive = survival[action, elapsed.clamp_max(last)]  # (B, 2) training segments this old
    later = survival[action[..., None], (elapsed[..., None] + ahead).clamp_max(last)]  # (B, 2, P)
    alive = alive[..., None].to(later.dtype)  # (B, 2, 1)
    return torch.where(alive > 0, (alive - later) / alive.clamp_min(1), torch.ones_like(later))
