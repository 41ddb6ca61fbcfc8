"""Input embeddings: linear projections of X^V, X^E, u into d_MP, rotated (RoPE) at each history
step's frame id relative to t; globals are tiled over H before the rotation (section IV-B)."""

from __future__ import annotations

from torch import Tensor, nn

from taskgraph_models.models.features import (
    edge_features,
    global_features,
    node_features,
    relative_frames,
)
from taskgraph_models.models.rope import RotaryEmbedding


class NodeEmbedding(nn.Module):
    """X^V (B, N, H, n_objects [+ 3]) -> h_v (B, N, H, D)."""

    def __init__(self, d: int, n_objects: int, rope_base: float, geometry: bool = True) -> None:
        super().__init__()
        self.n_objects, self.geometry = n_objects, geometry
        self.proj = nn.Linear(n_objects + (3 if geometry else 0), d)
        self.rope = RotaryEmbedding(d, rope_base)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        x_v = node_features(batch, self.n_objects, self.geometry)  # (B, N, H, d_V)
        return self.rope(self.proj(x_v), relative_frames(batch)[:, None])  # (B, N, H, D)


class GraphEmbedding(nn.Module):
    """X^V, X^E, u -> h_v (B, N, H, D), f_vw (B, N, N, H, D), g_u (B, H, D).

    ``n_tasks=0``: no global input, g_u starts at zero (rotating zero is zero)."""

    def __init__(self, d: int, n_objects: int, n_relations: int, n_tasks: int, rope_base: float,
                 geometry: bool = True) -> None:  # fmt: skip
        super().__init__()
        self.n_relations, self.n_tasks = n_relations, n_tasks
        self.node = NodeEmbedding(d, n_objects, rope_base, geometry)
        self.edge = nn.Linear(n_relations, d)
        self.glob = nn.Linear(n_tasks, d) if n_tasks else None
        self.rope = self.node.rope

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        rel = relative_frames(batch)  # (B, H)
        B, H = rel.shape
        h = self.node(batch)  # (B, N, H, D)
        x_e = edge_features(batch, self.n_relations)  # (B, N, N, H, R)
        f = self.rope(self.edge(x_e), rel[:, None, None])  # (B, N, N, H, D)
        if self.glob is None:
            return h, f, h.new_zeros(B, H, h.shape[-1])
        u = self.glob(global_features(batch, self.n_tasks))  # (B, D)
        g = self.rope(u[:, None].expand(-1, H, -1), rel)  # (B, D) -> (B, H, D) tiled
        return h, f, g
