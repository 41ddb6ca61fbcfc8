"""The model zoo: names -> (config class, model class, what it encodes, the paper's size)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from bimacs_pipeline.config_io import from_dict
from bimacs_pipeline.graphs.config import WindowSpec
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.models.base import TaskGraphModel
from taskgraph_models.models.configuration import (
    DecoderOnlyConfig,
    DreherConfig,
    LagamtzisConfig,
    ModelConfig,
    MPNNConfig,
    TransformerConfig,
    VocabSizes,
)
from taskgraph_models.models.decoder_only import DecoderOnlyModel
from taskgraph_models.models.dreher import DreherModel
from taskgraph_models.models.lagamtzis import LagamtzisModel
from taskgraph_models.models.mpnn import MPNNModel
from taskgraph_models.models.transformer import TransformerModel


@dataclass(frozen=True)
class ModelSpec:
    name: str
    config_class: type[ModelConfig]
    model_class: type[TaskGraphModel]
    description: str  # what it encodes
    paper_parameters: int  # section V-A, with the KIT vocabulary


MODELS: dict[str, ModelSpec] = {
    s.name: s
    for s in (
        ModelSpec("mpnn", MPNNConfig, MPNNModel,
                  "object ids + geometry (nodes), relations (edges), task (global); K=3 MPNN "
                  "with temporal attention", 449_000),
        ModelSpec("dreher", DreherConfig, DreherModel,
                  "object ids (nodes), relations (edges), task (global), no geometry; one "
                  "shared block x10", 313_000),
        ModelSpec("lagamtzis", LagamtzisConfig, LagamtzisModel,
                  "object ids + geometry, node embeddings only (no edge/global features); "
                  "20 RGCN blocks", 462_000),
        ModelSpec("transformer", TransformerConfig, TransformerModel,
                  "object ids + geometry as a token sequence, no graph or relations; 8 layers",
                  418_000),
        ModelSpec("decoder_only", DecoderOnlyConfig, DecoderOnlyModel,
                  "object ids + geometry projected straight into the decoder, no encoder",
                  216_000),
    )
}  # fmt: skip


def _vocab_sizes(vocab: VocabSizes | Vocabulary | dict[str, int] | None) -> VocabSizes:
    if vocab is None or isinstance(vocab, VocabSizes):
        return vocab or VocabSizes()
    if isinstance(vocab, Vocabulary):
        return VocabSizes.from_vocabulary(vocab)
    return VocabSizes(**vocab)


def make_config(name: str, vocab: VocabSizes | Vocabulary | dict[str, int] | None = None,
                **overrides: Any) -> ModelConfig:  # fmt: skip
    """The named model's config: paper defaults, then ``overrides`` (its fields; ``decoder``
    may be a :class:`DecoderConfig` or a dict of the fields that differ from the model's
    default decoder, ``window`` a :class:`WindowSpec` or a dict of its fields)."""
    spec = get_spec(name)
    if isinstance(dec := overrides.get("decoder"), dict):
        overrides["decoder"] = dataclasses.replace(spec.config_class().decoder, **dec)
    if isinstance(window := overrides.get("window"), dict):
        overrides["window"] = from_dict(WindowSpec, window)
    fields = {f.name for f in dataclasses.fields(spec.config_class)}
    unknown = set(overrides) - fields
    if unknown:
        raise TypeError(f"{name}: unknown config fields {sorted(unknown)}; known: {sorted(fields)}")
    return spec.config_class(vocab=_vocab_sizes(vocab), **overrides)


def build_model(name: str, vocab: VocabSizes | Vocabulary | dict[str, int] | None = None,
                config: ModelConfig | None = None, **overrides: Any) -> TaskGraphModel:  # fmt: skip
    """``build_model("mpnn")``; ``build_model("dreher", vocab, iterations=5)``;
    ``build_model("mpnn", decoder={"teacher_forcing": True})``;
    ``build_model("mpnn", vocab, window=store.meta.window)``; or a ready ``config``."""
    spec = get_spec(name)
    if config is None:
        config = make_config(name, vocab, **overrides)
    elif overrides or vocab is not None:
        raise TypeError("pass either config or vocab/overrides, not both")
    if not isinstance(config, spec.config_class):
        raise TypeError(f"{name} needs a {spec.config_class.__name__}, got {type(config).__name__}")
    return spec.model_class(config)


def get_spec(name: str) -> ModelSpec:
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(MODELS)}")
    return MODELS[name]


def count_parameters(model: TaskGraphModel) -> dict[str, int]:
    enc = sum(p.numel() for p in model.encoder_parameters())
    dec = sum(p.numel() for p in model.decoder_parameters())
    return {"encoder": enc, "decoder": dec, "total": enc + dec}


def parameter_table(vocab: VocabSizes | Vocabulary | dict[str, int] | None = None) -> list[dict]:
    """One row per registered model at the paper's settings: name, parameters (total), encoder
    and decoder parameters, the paper's count, the relative difference, what it encodes."""
    rows = []
    for name, spec in MODELS.items():
        n = count_parameters(build_model(name, vocab))
        rows.append({
            "name": name, "parameters": n["total"], "encoder": n["encoder"],
            "decoder": n["decoder"], "paper": spec.paper_parameters,
            "difference": n["total"] / spec.paper_parameters - 1.0,
            "encodes": spec.description,
        })  # fmt: skip
    return rows
