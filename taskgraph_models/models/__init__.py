"""The model zoo: the paper's MPNN encoder, its four baselines, the shared multi-stage decoder.

Usage::

    from taskgraph_models.models import build_model

    model = build_model("mpnn")  # paper defaults, KIT vocabulary
    out = model(batch)  # batch: GraphWindows.batch(idx)
    out["horizon_action"]  # (B, 2, P, A) logits

See docs/models.md.
"""

from taskgraph_models.models.base import OUTPUT_SHAPES, Encoded, TaskGraphModel
from taskgraph_models.models.configuration import (
    DecoderConfig,
    DecoderOnlyConfig,
    DreherConfig,
    LagamtzisConfig,
    ModelConfig,
    MPNNConfig,
    TransformerConfig,
    VocabSizes,
)
from taskgraph_models.models.registry import (
    MODELS,
    ModelSpec,
    build_model,
    count_parameters,
    make_config,
    parameter_table,
)

__all__ = [
    "MODELS",
    "OUTPUT_SHAPES",
    "DecoderConfig",
    "DecoderOnlyConfig",
    "DreherConfig",
    "Encoded",
    "LagamtzisConfig",
    "MPNNConfig",
    "ModelConfig",
    "ModelSpec",
    "TaskGraphModel",
    "TransformerConfig",
    "VocabSizes",
    "build_model",
    "count_parameters",
    "make_config",
    "parameter_table",
]
