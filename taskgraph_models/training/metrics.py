"""The paper's metrics: accuracies of a_{t+1}, a_F, a_{t+1:t+P}, o_{t+1}, o_F, o_{t+1:t+P}
(pooled over both hands and the P steps, unlabelled entries ignored) and the motion RMSE in
metres: sqrt of the mean squared Euclidean error of the predicted box centres over the valid
(object, step) entries, after undoing the standardisation."""

from __future__ import annotations

from collections import defaultdict

import torch
from torch import Tensor

from taskgraph_models.data import IGNORE

#: metric name -> (output key, label key)
ACCURACIES = {
    "a_next": ("next_action", "next_action"),
    "a_future": ("future_action", "future_action"),
    "a_horizon": ("horizon_action", "horizon_action"),
    "o_next": ("next_object", "next_object"),
    "o_future": ("future_object", "future_object"),
    "o_horizon": ("horizon_object", "horizon_object"),
}
METRICS = (*ACCURACIES, "motion_rmse_m")


class MetricAccumulator:
    """Sums over batches; :meth:`result` gives the metrics of everything added."""

    def __init__(self, std: Tensor) -> None:
        self.std = std  # (3,) standardisation scale: metres per standardised unit
        self.correct: dict[str, float] = defaultdict(float)
        self.count: dict[str, float] = defaultdict(float)

    @torch.no_grad()
    def add(self, out: dict[str, Tensor], batch: dict[str, Tensor]) -> None:
        for name, (o, y) in ACCURACIES.items():
            target = batch[y]
            keep = target != IGNORE
            pred = out[o].argmax(-1)
            self.correct[name] += float(((pred == target) & keep).sum())
            self.count[name] += float(keep.sum())
        m = batch["motion_mask"]  # (B, N, P)
        diff = (out["motion"] - batch["motion"]) * self.std.to(out["motion"].device)  # metres
        self.correct["motion_rmse_m"] += float((diff.pow(2).sum(-1) * m).sum())
        self.count["motion_rmse_m"] += float(m.sum())

    def result(self) -> dict[str, float]:
        res = {}
        for name in METRICS:
            n = self.count[name]
            v = self.correct[name] / n if n else float("nan")
            res[name] = v**0.5 if name == "motion_rmse_m" else v
        return res
