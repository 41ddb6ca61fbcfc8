"""The semantic-geometric graph representation (paper section IV-A) and its shards."""

from bimacs_pipeline.graphs.build import BuildResult, build_graphs
from bimacs_pipeline.graphs.config import GraphConfig, RelationSettings, WindowSpec
from bimacs_pipeline.graphs.format import SHARD_FORMAT_VERSION, ShardLayout, ShardMeta
from bimacs_pipeline.graphs.store import GraphStore, read_store

__all__ = [
    "SHARD_FORMAT_VERSION", "BuildResult", "GraphConfig", "GraphStore", "RelationSettings",
    "ShardLayout", "ShardMeta", "WindowSpec", "build_graphs", "read_store",
]  # fmt: skip
