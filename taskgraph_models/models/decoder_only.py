"""Decoder-only baseline: no encoder. Node features (object ids and geometry) are projected
into the embedding space (and rotated at their frame ids) and fed straight to the decoder;
g_u is their masked mean over the real nodes."""

from __future__ import annotations

from torch import Tensor, nn

from taskgraph_models.models.base import Encoded, TaskGraphModel
from taskgraph_models.models.configuration import DecoderOnlyConfig
from taskgraph_models.models.decoder import MultiStageDecoder
from taskgraph_models.models.embedding import NodeEmbedding
from taskgraph_models.models.features import pool_nodes


class ProjectionEncoder(nn.Module):
    """The input projection only (its parameters count as the "encoder" for freezing)."""

    def __init__(self, cfg: DecoderOnlyConfig) -> None:
        super().__init__()
        self.embed = NodeEmbedding(cfg.d_mp, cfg.vocab.n_objects, cfg.rope_base)

    def forward(self, batch: dict[str, Tensor]) -> Encoded:
        h = self.embed(batch)  # (B, N, H, D)
        node_mask = batch["node_mask"]
        return Encoded(h, pool_nodes(h, node_mask), node_mask, batch["hist_mask"])


class DecoderOnlyModel(TaskGraphModel):
    def __init__(self, config: DecoderOnlyConfig | None = None) -> None:
        cfg = config or DecoderOnlyConfig()
        dec = MultiStageDecoder(cfg.decoder, cfg.vocab, cfg.window, cfg.d_mp, cfg.rope_base)
        super().__init__(cfg, ProjectionEncoder(cfg), dec)
