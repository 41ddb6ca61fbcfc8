"""Rotary position embeddings (RoFormer, Su et al. 2024) keyed by an integer frame id per entry.

The paper rotates the *embeddings themselves* (not the attention queries/keys): every entry of
h_v, f_vw, g_u (and of the decoder queries) is rotated by the angle its frame id selects.
Frame ids are made relative to the sample's current frame t (``frame - t``), so the current
frame is position 0, the history negative and the prediction horizon positive; a model never
sees the absolute time in a take.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class RotaryEmbedding(nn.Module):
    """Rotate pairs of features ``(x_i, x_{i + D/2})`` by ``pos * base^(-2i/D)``.

    ``x`` (..., D) and ``pos`` (...) broadcastable against ``x.shape[:-1]`` (integer frames)::

        rope = RotaryEmbedding(64)
        h = rope(h, rel[:, None, :])  # (B, N, H, D), (B, 1, H) -> (B, N, H, D)
    """

    inv_freq: Tensor

    def __init__(self, dim: int, base: float = 10000.0) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"RoPE needs an even width, got {dim}")
        inv_freq = base ** (-torch.arange(0, dim, 2, dtype=torch.float64) / dim)  # (D/2,)
        self.register_buffer("inv_freq", inv_freq.float(), persistent=False)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        angle = pos.to(x.dtype)[..., None] * self.inv_freq.to(x.dtype)  # (..., D/2)
        cos, sin = angle.cos(), angle.sin()
        x1, x2 = x.chunk(2, dim=-1)  # (..., D/2) each
        return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)  # (..., D)
