"""What every encoder returns, and the full model: an encoder plus the shared decoder."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from torch import Tensor, nn

from taskgraph_models.models.configuration import ModelConfig

#: The keys of a model's output, with their shapes (A actions, O + 1 object classes).
OUTPUT_SHAPES: dict[str, str] = {
    "next_action": "(B, 2, A)",
    "next_object": "(B, 2, O + 1)",
    "future_action": "(B, 2, A)",
    "future_object": "(B, 2, O + 1)",
    "horizon_action": "(B, 2, P, A)",
    "horizon_object": "(B, 2, P, O + 1)",
    "motion": "(B, N, P, 3)",
}


@dataclass
class Encoded:
    """An encoder's output. Encoders without global features derive ``g_u`` by a masked mean
    over the real nodes at each history step (:func:`features.pool_nodes`)."""

    h_v: Tensor  # (B, N, H, D) node embeddings
    g_u: Tensor  # (B, H, D) global embeddings
    node_mask: Tensor  # (B, N) bool, False = padding node
    hist_mask: Tensor  # (B, H) bool, False = history step before the take's start


class TaskGraphModel(nn.Module):
    """``encoder(batch) -> Encoded``, then ``decoder(encoded, batch) -> outputs`` (the keys of
    :data:`OUTPUT_SHAPES`). Sub-modules are injected; the per-model subclasses build them from
    their config. ``model.encoder`` / ``model.decoder`` split the parameters for decoder-only
    finetuning (:meth:`freeze_encoder`)."""

    def __init__(self, config: ModelConfig, encoder: nn.Module, decoder: nn.Module) -> None:
        super().__init__()
        self.config = config
        self.encoder = encoder
        self.decoder = decoder
        self.encoder_frozen = False

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        return self.decoder(self.encoder(batch), batch)

    def encode(self, batch: dict[str, Tensor]) -> Encoded:
        return self.encoder(batch)

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        return self.encoder.parameters()

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        return self.decoder.parameters()

    def freeze_encoder(self, frozen: bool = True) -> None:
        """``requires_grad = not frozen`` on every encoder parameter; a frozen encoder also
        stays in eval mode (no dropout) through later ``model.train()`` calls."""
        self.encoder_frozen = frozen
        for p in self.encoder.parameters():
            p.requires_grad_(not frozen)
        self.train(self.training)

    def train(self, mode: bool = True) -> TaskGraphModel:
        super().train(mode)
        if self.encoder_frozen:
            self.encoder.eval()
        return self

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)
