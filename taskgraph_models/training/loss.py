"""The paper's training objective (section IV-D).

    L = sum_a CE_a + sum_o CE_o + beta_MSE * MSE(x_{t+1:t+P})

over the action objectives {a_{t+1}, a_F, a_{t+1:t+P}} and the object objectives
{o_{t+1}, o_F, o_{t+1:t+P}}, each a class-frequency-weighted cross-entropy pooled over both
hands (and the P steps), with unlabelled entries (-1) ignored. The class weights are inverse
class frequencies of the training split's labels (all frames, both hands), normalised to mean
1 over the classes that occur; unseen classes get weight 1 (``TrainConfig.class_weights``
switches the weighting off). MSE is the mean over the valid (node, step) entries and the three
axes, of standardised coordinates or, given the standardisation ``scale`` (3,), of metres: the
unit beta_MSE weighs is not stated in the paper (docs/training.md measures both).

With ``huber`` > 0 (``TrainConfig.motion_huber``, in the unit of the MSE: metres by default) an
entry's squared Euclidean error e^2 is replaced past ``huber`` by 2 huber e - huber^2 (the
same value and slope at e = huber, linear beyond): the loss is the paper's MSE wherever an
entry is off by less than ``huber``, and a box that jumps (a detector artefact in the target)
pulls with a bounded gradient instead of one growing with the jump (docs/training.md, "A
robust motion loss").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from taskgraph_models.batch import IGNORE, object_class
from taskgraph_models.data import GraphWindows

ACTION_TERMS = ("next_action", "future_action", "horizon_action")
OBJECT_TERMS = ("next_object", "future_object", "horizon_object")


def inverse_frequency(labels: np.ndarray, n_classes: int) -> Tensor:
    """Weights ~ 1 / count, mean 1 over the classes present; absent classes weigh 1."""
    labels = labels[labels >= 0]
    counts = np.bincount(labels, minlength=n_classes).astype(np.float64)
    w = np.ones(n_classes)
    seen = counts > 0
    if seen.any():
        inv = 1.0 / counts[seen]
        w[seen] = inv / inv.mean()
    return torch.tensor(w, dtype=torch.float32)


@dataclass
class LossTerms:
    total: Tensor
    terms: dict[str, Tensor]


class TaskLoss(torch.nn.Module):
    """Weighted CE on every action/object objective plus beta_MSE times the motion MSE."""

    def __init__(self, action_weight: Tensor, object_weight: Tensor, beta_mse: float = 1000.0,
                 scale: np.ndarray | None = None, huber: float = 0.0) -> None:  # fmt: skip
        super().__init__()
        if not huber >= 0.0:
            raise ValueError(f"huber must be >= 0 (0: squared error), got {huber}")
        self.huber = float(huber)
        self.register_buffer("action_weight", action_weight)
        self.register_buffer("object_weight", object_weight)
        self.register_buffer(
            "scale", torch.ones(3) if scale is None else torch.as_tensor(scale, dtype=torch.float32)
        )  # (3,) metres per standardised unit, or ones
        self.beta_mse = beta_mse

    @classmethod
    def from_dataset(
        cls, ds: GraphWindows, beta_mse: float = 1000.0, scale: np.ndarray | None = None,
        huber: float = 0.0,
    ) -> TaskLoss:
        """Class weights from the labels of the dataset's frames (the training split)."""
        st = ds.store
        act = st.action[ds.frames]
        obj = object_class(st.object_[ds.frames], act, ds.n_objects)
        n_act = len(st.meta.vocabulary["actions"])
        return cls(
            inverse_frequency(act.ravel(), n_act),
            inverse_frequency(obj.ravel(), ds.n_objects + 1),
            beta_mse,
            scale,
            huber,
        )

    @classmethod
    def uniform(
        cls, ds: GraphWindows, beta_mse: float = 1000.0, scale: np.ndarray | None = None,
        huber: float = 0.0,
    ) -> TaskLoss:
        n_act = len(ds.store.meta.vocabulary["actions"])
        return cls(torch.ones(n_act), torch.ones(ds.n_objects + 1), beta_mse, scale, huber)

    def _ce(self, logits: Tensor, target: Tensor, weight: Tensor) -> Tensor:
        C = logits.shape[-1]
        flat_t = target.reshape(-1)
        if not (flat_t != IGNORE).any():
            return logits.sum() * 0.0
        return F.cross_entropy(
            logits.reshape(-1, C).float(), flat_t, weight=weight, ignore_index=IGNORE
        )  # (B*2[*P], C)

    def forward(self, out: dict[str, Tensor], batch: dict[str, Tensor]) -> LossTerms:
        terms: dict[str, Tensor] = {}
        for name in ACTION_TERMS:
            terms[name] = self._ce(out[name], batch[name], self.action_weight)
        for name in OBJECT_TERMS:
            terms[name] = self._ce(out[name], batch[name], self.object_weight)
        m = batch["motion_mask"]  # (B, N, P)
        err = ((out["motion"].float() - batch["motion"]) * self.scale).pow(2).sum(-1)  # (B, N, P)
        if self.huber:
            d = self.huber
            r = err.clamp_min(1e-12).sqrt()  # (B, N, P) Euclidean error (the clamp: sqrt's slope)
            err = torch.where(r <= d, err, 2 * d * r - d * d)
        terms["motion_mse"] = (err * m).sum() / (3 * m.sum()).clamp_min(1)
        total = sum(v for k, v in terms.items() if k != "motion_mse")
        total = total + self.beta_mse * terms["motion_mse"]
        return LossTerms(total, terms)
