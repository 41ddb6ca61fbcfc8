"""Lagamtzis et al. (2023) baseline: a deep relational GCN that updates node embeddings only.

Nodes are (object, history step) pairs with object ids and geometry; there are no edge or
global features. The relation *types* of the RGCN are the graph's connectivity, not the
semantic relations: ``spatial`` (another real object at the same step) and ``temporal`` (the
same object at the previous or next valid step), plus the self-connection::

    h += alpha(W_0 LN(h) + W_s mean_spatial LN(h) + W_t mean_temporal LN(h) + b)

(pre-LN residual blocks and a final LayerNorm: the paper is silent on how 20 blocks are kept
trainable).
"""

from __future__ import annotations

from torch import Tensor, nn
from torch.nn import functional as F

from taskgraph_models.models.base import Encoded, TaskGraphModel
from taskgraph_models.models.configuration import LagamtzisConfig
from taskgraph_models.models.decoder import MultiStageDecoder
from taskgraph_models.models.embedding import NodeEmbedding
from taskgraph_models.models.features import pool_nodes
from taskgraph_models.models.mlp import ConcatLinear, alpha


def spatial_mean(x: Tensor, node_mask: Tensor) -> Tensor:
    """(B, N, H, D) -> mean over the *other* real nodes at the same step (B, N, H, D)."""
    m = node_mask[:, :, None, None].to(x.dtype)  # (B, N, 1, 1)
    total = (x * m).sum(1, keepdim=True)  # (B, 1, H, D)
    count = m.sum(1, keepdim=True)  # (B, 1, 1, 1)
    return (total - x * m) / (count - m).clamp(min=1.0)


def temporal_mean(x: Tensor, hist_mask: Tensor) -> Tensor:
    """(B, N, H, D) -> mean of the valid neighbours at steps h - 1 and h + 1 (B, N, H, D)."""
    m = hist_mask.to(x.dtype)[:, None, :, None]  # (B, 1, H, 1)
    xm = x * m
    prev = F.pad(xm, (0, 0, 1, 0))[:, :, :-1]  # (B, N, H, D), step h - 1
    nxt = F.pad(xm, (0, 0, 0, 1))[:, :, 1:]  # (B, N, H, D), step h + 1
    count = F.pad(m, (0, 0, 1, 0))[:, :, :-1] + F.pad(m, (0, 0, 0, 1))[:, :, 1:]  # (B, 1, H, 1)
    return (prev + nxt) / count.clamp(min=1.0)


class RGCNBlock(nn.Module):
    def __init__(self, d: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.W = ConcatLinear([d, d, d], d)  # [W_0 | W_spatial | W_temporal], one bias

    def forward(self, h: Tensor, node_mask: Tensor, hist_mask: Tensor) -> Tensor:
        x = self.norm(h)  # (B, N, H, D)
        return h + alpha(self.W(x, spatial_mean(x, node_mask), temporal_mean(x, hist_mask)))


class LagamtzisEncoder(nn.Module):
    def __init__(self, cfg: LagamtzisConfig) -> None:
        super().__init__()
        self.embed = NodeEmbedding(cfg.d_mp, cfg.vocab.n_objects, cfg.rope_base)
        self.blocks = nn.ModuleList(RGCNBlock(cfg.d_mp) for _ in range(cfg.n_blocks))
        self.norm = nn.LayerNorm(cfg.d_mp)  # final norm of the pre-LN stack

    def forward(self, batch: dict[str, Tensor]) -> Encoded:
        node_mask, hist_mask = batch["node_mask"], batch["hist_mask"]
        h = self.embed(batch)  # (B, N, H, D)
        for block in self.blocks:
            h = block(h, node_mask, hist_mask)
        h = self.norm(h)  # (B, N, H, D)
        return Encoded(h, pool_nodes(h, node_mask), node_mask, hist_mask)


class LagamtzisModel(TaskGraphModel):
    def __init__(self, config: LagamtzisConfig | None = None) -> None:
        cfg = config or LagamtzisConfig()
        dec = MultiStageDecoder(cfg.decoder, cfg.vocab, cfg.window, cfg.d_mp, cfg.rope_base)
        super().__init__(cfg, LagamtzisEncoder(cfg), dec)
