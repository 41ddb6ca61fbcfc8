"""Dreher et al. (2020) baseline: an iterative graph network on object ids (nodes) and semantic
relations (edges), no geometry; ONE block, its weights shared across all iterations, and no
residual connections (the updates replace the embeddings).

The paper is silent on the rest; we follow the encode-process-decode pattern of the graph
network framework (Battaglia et al. 2018; graph_nets) that the original builds on: the shared
core sees the encoded input concatenated with the current latent, ``[x_0; x]``, and every update
ends in a LayerNorm. Without them the 10 shared iterations over-smooth the nodes into one
embedding near zero (measured at init: node spread 0.24 after 1 iteration, 0.001 after 10;
with them 0.05 after 10). No temporal attention: each history step is encoded on its own; time
enters through RoPE and the decoder.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from taskgraph_models.models.base import Encoded, TaskGraphModel
from taskgraph_models.models.blocks import EdgeBlock, GlobalBlock, GraphNetwork, NodeBlock
from taskgraph_models.models.configuration import DreherConfig
from taskgraph_models.models.decoder import MultiStageDecoder
from taskgraph_models.models.embedding import GraphEmbedding
from taskgraph_models.models.features import pair_mask


class DreherEncoder(nn.Module):
    def __init__(self, cfg: DreherConfig) -> None:
        super().__init__()
        D, dh, v = cfg.d_mp, cfg.block_hidden, cfg.vocab
        n_global = v.n_tasks if cfg.use_task else 0
        self.iterations = cfg.iterations
        self.embed = GraphEmbedding(D, v.n_objects, v.n_relations, n_global, cfg.rope_base,
                                    geometry=False)  # fmt: skip
        self.block = GraphNetwork(
            EdgeBlock(D, dh, residual=False, norm=True, d_in=2 * D),
            NodeBlock(D, dh, residual=False, norm=True, d_in=2 * D, reduce=cfg.aggregation),
            GlobalBlock(D, dh, residual=False, norm=True, d_in=2 * D),
        )

    def forward(self, batch: dict[str, Tensor]) -> Encoded:
        node_mask = batch["node_mask"]
        h0, f0, g0 = self.embed(batch)  # (B, N, H, D), (B, N, N, H, D), (B, H, D)
        pair = pair_mask(node_mask)  # (B, N, N)
        h, f, g = h0, f0, g0
        for _ in range(self.iterations):  # the core sees [x_0; x]: (..., 2D) -> (..., D)
            h, f, g = self.block(torch.cat([h0, h], -1), torch.cat([f0, f], -1),
                                 torch.cat([g0, g], -1), node_mask, pair)  # fmt: skip
        return Encoded(h, g, node_mask, batch["hist_mask"])


class DreherModel(TaskGraphModel):
    def __init__(self, config: DreherConfig | None = None) -> None:
        cfg = config or DreherConfig()
        dec = MultiStageDecoder(cfg.decoder, cfg.vocab, cfg.window, cfg.d_mp, cfg.rope_base)
        super().__init__(cfg, DreherEncoder(cfg), dec)
