"""Transformer baseline: a classical transformer encoder over the sequence of (object, history
step) node features (object ids and geometry), without graph structure or relations. Every
token attends to every real token of the window; padding nodes and invalid steps are masked."""

from __future__ import annotations

from torch import Tensor, nn

from taskgraph_models.models.attention import EncoderLayer
from taskgraph_models.models.base import Encoded, TaskGraphModel
from taskgraph_models.models.configuration import TransformerConfig
from taskgraph_models.models.decoder import MultiStageDecoder
from taskgraph_models.models.embedding import NodeEmbedding
from taskgraph_models.models.features import pool_nodes


class TransformerEncoder(nn.Module):
    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        D = cfg.d_mp
        self.embed = NodeEmbedding(D, cfg.vocab.n_objects, cfg.rope_base)
        self.layers = nn.ModuleList(
            EncoderLayer(D, cfg.n_heads, cfg.d_ff) for _ in range(cfg.n_layers)
        )
        self.norm = nn.LayerNorm(D)

    def forward(self, batch: dict[str, Tensor]) -> Encoded:
        node_mask, hist_mask = batch["node_mask"], batch["hist_mask"]
        h = self.embed(batch)  # (B, N, H, D)
        B, N, H, D = h.shape
        x = h.reshape(B, N * H, D)  # (B, N * H, D)
        mask = (node_mask[:, :, None] & hist_mask[:, None, :]).reshape(B, N * H)  # (B, N * H)
        for layer in self.layers:
            x = layer(x, mask)
        h = self.norm(x).view(B, N, H, D)  # (B, N, H, D)
        return Encoded(h, pool_nodes(h, node_mask), node_mask, hist_mask)


class TransformerModel(TaskGraphModel):
    def __init__(self, config: TransformerConfig | None = None) -> None:
        cfg = config or TransformerConfig()
        dec = MultiStageDecoder(cfg.decoder, cfg.vocab, cfg.window, cfg.d_mp, cfg.rope_base)
        super().__init__(cfg, TransformerEncoder(cfg), dec)
