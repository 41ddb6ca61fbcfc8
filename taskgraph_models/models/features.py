"""The graph's input features (section IV-A) and the masked aggregation helpers.

``X^V`` (B, N, H, n_objects [+ 3]): one-hot object id [; standardised xyz], zero rows for
padding nodes and zero xyz where a detection is missing. ``X^E`` (B, N, N, H, n_relations):
the relation bitmask unpacked to a multi-hot vector (subject i -> object j). ``u`` (B, n_tasks):
one-hot task id.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F


def one_hot(index: Tensor, n: int) -> Tensor:
    """Float one-hot of an integer tensor; negative entries (padding, unlabelled) give zeros."""
    index = index.long()
    return F.one_hot(index.clamp(min=0), n).float() * (index >= 0)[..., None].float()


def node_features(batch: dict[str, Tensor], n_objects: int, geometry: bool = True) -> Tensor:
    """``X^V`` (B, N, H, d_V): ``[c_n; x_{n,t}]`` (``geometry=False``: ``c_n`` only)."""
    H = batch["hist_mask"].shape[1]
    c = one_hot(batch["node_object"], n_objects)  # (B, N, O)
    c = c[:, :, None].expand(-1, -1, H, -1)  # (B, N, H, O)
    if not geometry:
        return c
    valid = batch["pos_valid"] & batch["node_mask"][:, :, None] & batch["hist_mask"][:, None]
    valid = valid.float()  # (B, N, H)
    return torch.cat([c, batch["pos"].float() * valid[..., None]], dim=-1)  # (B, N, H, O + 3)


def edge_features(batch: dict[str, Tensor], n_relations: int) -> Tensor:
    """``X^E`` (B, N, N, H, R): bit r of ``edges`` -> entry r; zero for pairs with padding."""
    bits = torch.arange(n_relations, device=batch["edges"].device)  # (R,)
    multi = (batch["edges"].long()[..., None] >> bits) & 1  # (B, N, N, H, R)
    return multi.float() * pair_mask(batch["node_mask"])[:, :, :, None, None].float()


def global_features(batch: dict[str, Tensor], n_tasks: int) -> Tensor:
    """``u`` (B, n_tasks): one-hot task id."""
    return one_hot(batch["task"], n_tasks)


def relative_frames(batch: dict[str, Tensor]) -> Tensor:
    """(B, H) frame id of each history step relative to the current frame (<= 0)."""
    return batch["hist_frames"].long() - batch["t"].long()[:, None]


def pair_mask(node_mask: Tensor) -> Tensor:
    """(B, N, N) True for edges between two different real nodes (no self-loops)."""
    N = node_mask.shape[1]
    eye = torch.eye(N, dtype=torch.bool, device=node_mask.device)
    return node_mask[:, :, None] & node_mask[:, None, :] & ~eye  # (B, N, N)


def masked_mean(x: Tensor, mask: Tensor, dim: int | tuple[int, ...]) -> Tensor:
    """Mean of ``x`` over ``dim`` where ``mask`` (broadcastable, bool) is True; 0 if none."""
    m = mask.to(x.dtype)
    return (x * m).sum(dim) / m.sum(dim).clamp(min=1.0)


def masked_sum(x: Tensor, mask: Tensor, dim: int | tuple[int, ...]) -> Tensor:
    return (x * mask.to(x.dtype)).sum(dim)


def incoming(f: Tensor, mask: Tensor, reduce: str = "mean") -> Tensor:
    """Aggregate edges ``f`` (B, N, N, H, D) (sender i -> receiver j) onto receivers:
    (B, N, H, D) over the real senders i != j given by ``mask`` (B, N, N)."""
    m = mask[:, :, :, None, None]  # (B, N, N, 1, 1)
    return masked_mean(f, m, 1) if reduce == "mean" else masked_sum(f, m, 1)


def pool_nodes(h_v: Tensor, node_mask: Tensor) -> Tensor:
    """(B, N, H, D) -> (B, H, D): mean over real nodes (the g_u of encoders without globals)."""
    return masked_mean(h_v, node_mask[:, :, None, None], 1)


def pool_time(x: Tensor, hist_mask: Tensor) -> Tensor:
    """(B, H, D) -> (B, D): mean over valid history steps (the paper's bar g_u)."""
    return masked_mean(x, hist_mask[:, :, None], 1)
