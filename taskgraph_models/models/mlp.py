"""Small dense building blocks: the Leaky-ReLU alpha, a 2-layer MLP, a linear layer on a concat."""

from __future__ import annotations

import torch
from torch import Tensor, nn

#: alpha in the paper's update equations (slope: PyTorch's default 0.01; the paper is silent).
alpha = nn.functional.leaky_relu


class MLP(nn.Sequential):
    """``Linear -> Leaky-ReLU -> Linear``: the paper's 2-layer classifier."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int) -> None:
        super().__init__(nn.Linear(d_in, d_hidden), nn.LeakyReLU(), nn.Linear(d_hidden, d_out))


class ConcatLinear(nn.Module):
    """``W [x_1; ...; x_n] + b`` without materialising the concatenation.

    Same parameters as ``nn.Linear(sum(d_ins), d_out)``; the inputs only need to broadcast
    against each other, so ``[h_v; h_w]`` for all pairs costs two (B, N, H, D) products, not
    one (B, N, N, H, 2D) tensor::

        lin = ConcatLinear([64, 64], 64)
        f = lin(h[:, :, None], h[:, None, :])  # (B, N, 1, H, D), (B, 1, N, H, D) -> (B, N, N, H, D)
    """

    def __init__(self, d_ins: list[int], d_out: int) -> None:
        super().__init__()
        self.d_ins = list(d_ins)
        self.weight = nn.Parameter(torch.empty(d_out, sum(d_ins)))
        self.bias = nn.Parameter(torch.empty(d_out))
        ref = nn.Linear(sum(d_ins), d_out)  # the reference initialisation of nn.Linear
        with torch.no_grad():
            self.weight.copy_(ref.weight)
            self.bias.copy_(ref.bias)

    def forward(self, *xs: Tensor) -> Tensor:
        if len(xs) != len(self.d_ins):
            raise ValueError(f"expected {len(self.d_ins)} inputs, got {len(xs)}")
        ws = self.weight.split(self.d_ins, dim=1)
        out = nn.functional.linear(xs[0], ws[0], self.bias)  # the bias rides on the first product
        for x, w in zip(xs[1:], ws[1:]):
            out = out + x @ w.T
        return out
