"""A seed ensemble: several trained bundles of one fold used as one model.

The members are run on the same batch and their outputs averaged: every classifier's class
probabilities (the ensemble returns the log of the mean probability, so an argmax, a softmax
or a cross-entropy downstream reads it as it reads one model's logits) and the motion
(standardised coordinates; every member shares one standardiser, so the mean in standardised
units is the mean in metres). Averaging members that differ only in their seed is the deep
ensemble of Lakshminarayanan et al. (2017); ``docs/training.md`` ("Seed ensembles") has what it
measured on the real recordings.

Members must agree on what their numbers mean: the vocabulary and window of the data (checked
by :meth:`Bundle.from_pretrained`), and one standardiser (the fold's statistics). A member
trained on another fold is refused, naming both bundles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from bimacs_pipeline.graphs.config import WindowSpec
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.bundle import Bundle, BundleError

#: the output that is averaged as coordinates; every other output is a classifier's logits
MOTION = "motion"


class SeedEnsemble(nn.Module):
    """The mean of its members' predictions (see the module docstring); eval mode only."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.members = nn.ModuleList(members)
        self.eval()

    def train(self, mode: bool = True) -> SeedEnsemble:
        if mode:
            raise RuntimeError("a SeedEnsemble is for evaluation; train its members instead")
        return super().train(False)

    @torch.no_grad()
    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        outs = [m(batch) for m in self.members]
        keys = set(outs[0])
        if any(set(o) != keys for o in outs[1:]):
            raise ValueError("the ensemble's members return different outputs")
        log_n = math.log(len(outs))
        res = {}
        for k in outs[0]:
            stacked = torch.stack([o[k].float() for o in outs])  # (M, ...) members first
            if k == MOTION:
                res[k] = stacked.mean(0)
            else:  # log of the mean probability: logsumexp of the log-softmaxes - log M
                res[k] = torch.logsumexp(stacked.log_softmax(-1), dim=0) - log_n
        return res


def load_ensemble(
    paths: Sequence[Path],
    expect_vocabulary: Vocabulary | None = None,
    expect_window: WindowSpec | None = None,
) -> tuple[SeedEnsemble, list[Bundle]]:
    """The bundles at ``paths`` (each validated as :meth:`Bundle.from_pretrained` does) and
    their ensemble. Members with another standardiser than the first are refused: they were
    trained on another fold, and their coordinates mean something else."""
    bundles = [Bundle.from_pretrained(p, expect_vocabulary, expect_window) for p in paths]
    first = bundles[0].standardiser
    for p, b in zip(paths[1:], bundles[1:], strict=True):
        if b.standardiser != first:
            raise BundleError(
                f"{p}: its standardiser {b.standardiser.to_dict()} differs from that of "
                f"{paths[0]} ({first.to_dict()}): the members were trained on different folds"
            )
    return SeedEnsemble([b.model for b in bundles]), bundles
