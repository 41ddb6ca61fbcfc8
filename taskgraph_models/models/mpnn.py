"""MPNN (ours, section IV-B): K message-passing iterations with separate weights, residual
edge -> node -> global updates, alternating with temporal self-attention on nodes and edges::

    h, f, g = embed(X^V, X^E, u)               # RoPE at each step's frame id
    for k in 1..K:  h, f, g = GN_k(h, f, g);  h = TA^V_k(h);  f = TA^E_k(f)  (k < K)
"""

from __future__ import annotations

from torch import Tensor, nn

from taskgraph_models.models.base import Encoded, TaskGraphModel
from taskgraph_models.models.blocks import EdgeBlock, GlobalBlock, GraphNetwork, NodeBlock
from taskgraph_models.models.configuration import MPNNConfig
from taskgraph_models.models.decoder import MultiStageDecoder
from taskgraph_models.models.embedding import GraphEmbedding
from taskgraph_models.models.features import pair_mask
from taskgraph_models.models.temporal import TemporalAttention


class MPNNEncoder(nn.Module):
    def __init__(self, cfg: MPNNConfig) -> None:
        super().__init__()
        D, dh, v = cfg.d_mp, cfg.block_hidden, cfg.vocab
        self.embed = GraphEmbedding(D, v.n_objects, v.n_relations, v.n_tasks, cfg.rope_base)
        self.layers = nn.ModuleList(
            GraphNetwork(EdgeBlock(D, dh), NodeBlock(D, dh, reduce=cfg.aggregation),
                         GlobalBlock(D, dh))
            for _ in range(cfg.K)
        )  # fmt: skip
        self.node_attn = nn.ModuleList(
            TemporalAttention(D, cfg.temporal_heads) for _ in range(cfg.K)
        )
        # no edge attention after the last iteration: nothing reads f_vw^K
        self.edge_attn = nn.ModuleList(
            TemporalAttention(D, cfg.temporal_heads) for _ in range(cfg.K - 1)
        )

    def forward(self, batch: dict[str, Tensor]) -> Encoded:
        node_mask, hist_mask = batch["node_mask"], batch["hist_mask"]
        h, f, g = self.embed(batch)
        pair = pair_mask(node_mask)  # (B, N, N)
        for k, (gn, attn_v) in enumerate(zip(self.layers, self.node_attn)):
            h, f, g = gn(h, f, g, node_mask, pair)
            h = attn_v(h, hist_mask)  # (B, N, H, D)
            if k < len(self.edge_attn):
                f = self.edge_attn[k](f, hist_mask)  # (B, N, N, H, D)
        return Encoded(h, g, node_mask, hist_mask)


class MPNNModel(TaskGraphModel):
    def __init__(self, config: MPNNConfig | None = None) -> None:
        cfg = config or MPNNConfig()
        dec = MultiStageDecoder(cfg.decoder, cfg.vocab, cfg.window, cfg.d_mp, cfg.rope_base)
        super().__init__(cfg, MPNNEncoder(cfg), dec)
