"""The paper's metrics: accuracies of a_{t+1}, a_F, a_{t+1:t+P}, o_{t+1}, o_F, o_{t+1:t+P}
(pooled over both hands and the P steps, unlabelled entries ignored) and the motion RMSE in
metres: sqrt of the mean squared Euclidean error of the predicted box centres over the valid
(object, step) entries, after undoing the standardisation.

Beside every accuracy the balanced (macro) accuracy ``<name>_bal``: the mean over the classes
that occur in the targets of the per-class recall, so that what class-weighted cross-entropy
trades (rare classes against plain accuracy) is visible rather than hidden in one number.
Everything that is scored (models and the trivial floors of :mod:`.floors`) goes through
:class:`MetricAccumulator`, so the rows of a table are comparable by construction.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from taskgraph_models.batch import IGNORE
from taskgraph_models.device import to_device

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
BALANCED = tuple(f"{m}_bal" for m in ACCURACIES)


class MetricAccumulator:
    """Sums over batches; :meth:`result` gives the metrics of everything added."""

    def __init__(self, std: Tensor) -> None:
        self.std = torch.as_tensor(std, dtype=torch.float32)  # (3,) metres per standardised unit
        self.hits: dict[str, Tensor] = {}  # name -> (C,) correct predictions per target class
        self.support: dict[str, Tensor] = {}  # name -> (C,) targets per class
        self.sq_err = 0.0
        self.n_motion = 0.0

    @torch.no_grad()
    def add(self, out: dict[str, Tensor], batch: dict[str, Tensor]) -> None:
        for name, (o, y) in ACCURACIES.items():
            logits = out[o].float().cpu()
            C = logits.shape[-1]
            target = batch[y].cpu().reshape(-1)
            keep = target != IGNORE
            t = target[keep]
            hit = logits.argmax(-1).reshape(-1)[keep] == t
            sup = torch.bincount(t, minlength=C).double()
            cor = torch.bincount(t[hit], minlength=C).double()
            self.support[name] = self.support.get(name, 0) + sup
            self.hits[name] = self.hits.get(name, 0) + cor
        m = batch["motion_mask"].to(out["motion"].device)  # (B, N, P)
        diff = (out["motion"].float() - batch["motion"].to(out["motion"].device)) * self.std.to(
            out["motion"].device
        )  # (B, N, P, 3) metres
        self.sq_err += float((diff.pow(2).sum(-1) * m).sum())
        self.n_motion += float(m.sum())

    def result(self) -> dict[str, float]:
        res: dict[str, float] = {}
        nan = float("nan")
        for name in ACCURACIES:
            sup, hits = self.support.get(name), self.hits.get(name)
            if sup is None or not float(sup.sum()):
                res[name] = res[f"{name}_bal"] = nan
                continue
            res[name] = float(hits.sum() / sup.sum())
            seen = sup > 0
            res[f"{name}_bal"] = float((hits[seen] / sup[seen]).mean())
        res["motion_rmse_m"] = (self.sq_err / self.n_motion) ** 0.5 if self.n_motion else nan
        return res


def skill(val: dict[str, float], floors: dict[str, dict[str, float]]) -> float:
    """The mean skill over the paper's 7 metrics against the best trivial floor of each: an
    accuracy's skill is (acc - f) / (1 - f), the motion's (f - rmse) / f, with f the best floor
    on the same split; 0 is "as good as the floors", 1 perfect. Metrics with no labels (NaN)
    are left out of the mean."""
    parts = []
    for m in METRICS:
        v = val[m]
        fs = [fl[m] for fl in floors.values() if np.isfinite(fl[m])]
        if not np.isfinite(v) or not fs:
            continue
        if m == "motion_rmse_m":
            f = min(fs)
            parts.append((f - v) / f if f > 0 else 0.0)
        else:
            f = max(fs)
            parts.append((v - f) / (1.0 - f) if f < 1.0 else 0.0)
    return float(np.mean(parts)) if parts else float("nan")


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    ds,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    loss_fn: torch.nn.Module | None = None,
) -> dict[str, float]:
    """The metrics over every sample of ``ds`` (a ``GraphWindows``), in eval mode; with
    ``loss_fn`` also the sample-weighted mean ``loss`` (first key)."""
    was_training = model.training
    model.eval()
    acc = MetricAccumulator(torch.as_tensor(ds.std))
    total, n = 0.0, 0
    for b in ds.iter_batches(batch_size, shuffle=False):
        b = to_device(b, device)
        out = model(b)
        if loss_fn is not None:
            total += float(loss_fn(out, b).total) * len(b["t"])
            n += len(b["t"])
        acc.add(out, b)
    model.train(was_training)
    res = acc.result()
    return {"loss": total / max(n, 1), **res} if loss_fn is not None else res
