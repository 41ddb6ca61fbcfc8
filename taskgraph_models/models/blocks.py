"""The graph-network blocks of the MPNN (section IV-B): EdgeBlock -> NodeBlock -> GlobalBlock.

Every tensor keeps the history axis H: the blocks act on each history step independently (H is
a batch axis here; :mod:`temporal` mixes across it). Shapes: f (B, N, N, H, D) edge i -> j,
h (B, N, H, D), g (B, H, D); ``pair`` (B, N, N) marks edges between two real, different nodes.

Edge update (the paper's equation), node and global updates "follow similarly"::

    f_vw += alpha(W1 [alpha(W2 f_vw); alpha(W3 [h_v; h_w]); g_u])
    h_w  += alpha(W1 [alpha(W2 h_w);  alpha(W3 agg_v f_vw); g_u])          agg: mean|sum over v
    g_u  += alpha(W1 [alpha(W2 g_u);  alpha(W3 [mean_v h_v; mean_vw f_vw])])

``residual=False`` replaces instead of adding, ``norm=True`` applies a LayerNorm to the update
and ``d_in`` (default d) is the width of the blocks' inputs: the Dreher baseline feeds
``[x_0; x]`` of width 2d, in the style of graph_nets' EncodeProcessDecode with MLP + LayerNorm.
"""

from __future__ import annotations

from torch import Tensor, nn

from taskgraph_models.models.features import incoming, masked_mean
from taskgraph_models.models.mlp import ConcatLinear, alpha


class EdgeBlock(nn.Module):
    def __init__(self, d: int, d_hidden: int, residual: bool = True, norm: bool = False,
                 d_in: int | None = None) -> None:  # fmt: skip
        super().__init__()
        d_in = d_in or d
        self.residual = residual
        self.norm = nn.LayerNorm(d) if norm else nn.Identity()
        self.W2 = nn.Linear(d_in, d_hidden)
        self.W3 = ConcatLinear([d_in, d_in], d_hidden)
        self.W1 = ConcatLinear([d_hidden, d_hidden, d_in], d)

    def forward(self, f: Tensor, h: Tensor, g: Tensor) -> Tensor:
        own = alpha(self.W2(f))  # (B, N, N, H, dh)
        ends = alpha(self.W3(h[:, :, None], h[:, None, :]))  # (B, N, 1|N, H, D) -> (B, N, N, H, dh)
        m = self.norm(alpha(self.W1(own, ends, g[:, None, None])))  # (B, N, N, H, D)
        return f + m if self.residual else m


class NodeBlock(nn.Module):
    def __init__(self, d: int, d_hidden: int, residual: bool = True, norm: bool = False,
                 d_in: int | None = None, reduce: str = "mean") -> None:  # fmt: skip
        super().__init__()
        d_in = d_in or d
        self.residual, self.reduce = residual, reduce
        self.norm = nn.LayerNorm(d) if norm else nn.Identity()
        self.W2 = nn.Linear(d_in, d_hidden)
        self.W3 = nn.Linear(d, d_hidden)  # the updated edges have width d
        self.W1 = ConcatLinear([d_hidden, d_hidden, d_in], d)

    def forward(self, h: Tensor, f: Tensor, g: Tensor, pair: Tensor) -> Tensor:
        agg = incoming(f, pair, self.reduce)  # (B, N, H, D) over the senders of each node
        m = self.norm(alpha(self.W1(alpha(self.W2(h)), alpha(self.W3(agg)), g[:, None])))
        return h + m if self.residual else m


class GlobalBlock(nn.Module):
    def __init__(self, d: int, d_hidden: int, residual: bool = True, norm: bool = False,
                 d_in: int | None = None) -> None:  # fmt: skip
        super().__init__()
        self.residual = residual
        self.norm = nn.LayerNorm(d) if norm else nn.Identity()
        self.W2 = nn.Linear(d_in or d, d_hidden)
        self.W3 = ConcatLinear([d, d], d_hidden)
        self.W1 = ConcatLinear([d_hidden, d_hidden], d)

    def forward(self, g: Tensor, h: Tensor, f: Tensor, node_mask: Tensor, pair: Tensor) -> Tensor:
        h_bar = masked_mean(h, node_mask[:, :, None, None], 1)  # (B, H, D) over real nodes
        f_bar = masked_mean(f, pair[:, :, :, None, None], (1, 2))  # (B, H, D) over real edges
        m = self.norm(alpha(self.W1(alpha(self.W2(g)), alpha(self.W3(h_bar, f_bar)))))  # (B, H, D)
        return g + m if self.residual else m


class GraphNetwork(nn.Module):
    """One message-passing iteration, edges -> nodes -> globals, with injected blocks (PyG
    MetaLayer style)::

        gn = GraphNetwork(EdgeBlock(64, 32), NodeBlock(64, 32), GlobalBlock(64, 32))
        h, f, g = gn(h, f, g, node_mask, pair)  # (B, N, H, D), (B, N, N, H, D), (B, H, D)
    """

    def __init__(self, edge: EdgeBlock, node: NodeBlock, glob: GlobalBlock) -> None:
        super().__init__()
        self.edge, self.node, self.glob = edge, node, glob

    def forward(self, h: Tensor, f: Tensor, g: Tensor, node_mask: Tensor,
                pair: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
        f = self.edge(f, h, g)
        h = self.node(h, f, g, pair)
        g = self.glob(g, h, f, node_mask, pair)
        return h, f, g
