"""Temporal self-attention over the history axis H of node or edge embeddings (section IV-B)."""

from __future__ import annotations

import math

from torch import Tensor, nn

from taskgraph_models.models.attention import MultiHeadAttention


class TemporalAttention(nn.Module):
    """``x += MHA(LN(x))`` across H for every node / edge separately; invalid steps
    (``hist_mask`` False) are never attended to::

        ta = TemporalAttention(64, n_heads=2)
        h = ta(h, hist_mask)  # (B, N, H, D), (B, H) -> (B, N, H, D); also (B, N, N, H, D)
    """

    def __init__(self, d: int, n_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.attn = MultiHeadAttention(d, n_heads, dropout)

    def forward(self, x: Tensor, hist_mask: Tensor) -> Tensor:
        B, H, D = x.shape[0], x.shape[-2], x.shape[-1]
        M = math.prod(x.shape[1:-2])  # nodes N or edges N * N
        seq = self.norm(x).reshape(B * M, H, D)  # (B * M, H, D)
        mask = hist_mask[:, None, :].expand(B, M, H).reshape(B * M, H)  # (B * M, H)
        return x + self.attn(seq, seq, mask).view(x.shape)  # (B, ..., H, D)
