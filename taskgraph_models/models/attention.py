"""Multi-head attention with a NaN-free key mask, and pre-LN transformer layers built on it."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention; ``key_mask`` (B, Lk) or (B, Lq, Lk), True = attend.

    A query whose keys are all masked gets a zero output (and zero gradients) instead of NaN:
    such rows attend to key 0 inside the kernel and their output is zeroed afterwards.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.n_heads, self.dropout = n_heads, dropout
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, memory: Tensor, key_mask: Tensor | None = None) -> Tensor:
        B, Lq, D = x.shape
        Lk, nh = memory.shape[1], self.n_heads
        q = self.q(x).view(B, Lq, nh, D // nh).transpose(1, 2)  # (B, nh, Lq, Dh)
        k, v = self.kv(memory).view(B, Lk, 2, nh, D // nh).permute(2, 0, 3, 1, 4)  # (B, nh, Lk, Dh)
        mask = None
        if key_mask is not None:
            mask = key_mask if key_mask.dim() == 3 else key_mask[:, None, :]  # (B, Lq|1, Lk)
            alive = mask.any(-1, keepdim=True)  # (B, Lq|1, 1)
            first = torch.zeros_like(mask)
            first[..., 0] = True
            mask = (mask | (first & ~alive))[:, None]  # (B, 1, Lq|1, Lk)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)  # (B, nh, Lq, Dh)
        y = y.transpose(1, 2).reshape(B, Lq, D)  # (B, Lq, D)
        if key_mask is not None:
            y = y * alive.to(y.dtype)  # (B, Lq, D), zero where no key was visible
        return self.out(y)


class FeedForward(nn.Sequential):
    def __init__(self, d_model: int, d_ff: int, dropout: float = 0.0) -> None:
        super().__init__(
            nn.Linear(d_model, d_ff), nn.LeakyReLU(), nn.Dropout(dropout), nn.Linear(d_ff, d_model)
        )


class EncoderLayer(nn.Module):
    """Pre-LN ``x += SA(LN(x)); x += FF(LN(x))``."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attn = MultiHeadAttention(d_model, n_heads, dropout)
        self.ff = FeedForward(d_model, d_ff, dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        h = self.ln1(x)
        x = x + self.attn(h, h, key_mask)
        return x + self.ff(self.ln2(x))


class DecoderLayer(nn.Module):
    """Pre-LN ``x += SA(LN(x)); x += CA(LN(x), memory); x += FF(LN(x))``."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.ln1, self.ln2, self.ln3 = (nn.LayerNorm(d_model) for _ in range(3))
        self.self_attn = MultiHeadAttention(d_model, n_heads, dropout)
        self.cross_attn = MultiHeadAttention(d_model, n_heads, dropout)
        self.ff = FeedForward(d_model, d_ff, dropout)

    def forward(self, x: Tensor, memory: Tensor, query_mask: Tensor | None = None,
                memory_mask: Tensor | None = None) -> Tensor:  # fmt: skip
        h = self.ln1(x)
        x = x + self.self_attn(h, h, query_mask)
        x = x + self.cross_attn(self.ln2(x), memory, memory_mask)
        return x + self.ff(self.ln3(x))


class TransformerDecoder(nn.Module):
    """``n_layers`` decoder layers and a final LayerNorm (pre-LN convention)."""

    def __init__(self, d_model: int, n_layers: int, n_heads: int, d_ff: int,
                 dropout: float = 0.0) -> None:  # fmt: skip
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(d_model, n_heads, d_ff, dropout) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, memory: Tensor, query_mask: Tensor | None = None,
                memory_mask: Tensor | None = None) -> Tensor:  # fmt: skip
        for layer in self.layers:
            x = layer(x, memory, query_mask, memory_mask)
        return self.norm(x)
