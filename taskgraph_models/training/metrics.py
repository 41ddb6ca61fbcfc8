"""The paper's metrics: accuracies of a_{t+1}, a_F, a_{t+1:t+P}, o_{t+1}, o_F, o_{t+1:t+P}
(pooled over both hands and the P steps, unlabelled entries ignored) and the motion RMSE in
metres: sqrt of the mean squared Euclidean error of the predicted box centres over the valid
(object, step) entries, after undoing the standardisation.

Beside every accuracy the balanced (macro) accuracy ``<name>_bal``: the mean over the classes
that occur in the targets of the per-class recall, so that what class-weighted cross-entropy
trades (rare classes against plain accuracy) is visible rather than hidden in one number.
Everything that is scored (models and the trivial floors of :mod:`.floors`) goes through
:class:`MetricAccumulator`, so the rows of a table are comparable by construction;
:func:`evaluate_per_take` splits the same pass by take, one accumulator per take.
"""

from __future__ import annotations

import itertools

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


def window_takes(ds) -> np.ndarray:
    """(M,) the take index of every window of ``ds`` (a ``GraphWindows``), in window order."""
    return ds.store.take_of_frame[ds.frames]


def windows_per_take(ds) -> dict[int, int]:
    """Take index -> how many windows of ``ds`` lie in it (the takes with any)."""
    takes, counts = np.unique(window_takes(ds), return_counts=True)
    return dict(zip(takes.tolist(), counts.tolist(), strict=True))


@torch.no_grad()
def _accumulate(
    model: torch.nn.Module,
    ds,
    batch_size: int,
    device: str | torch.device,
    loss_fn: torch.nn.Module | None = None,
    per_take: bool = False,
) -> tuple[MetricAccumulator, dict[int, MetricAccumulator], float]:
    """One pass over ``ds`` in eval mode: the pooled accumulator, one per take (with
    ``per_take``; else empty) and the sample-weighted mean loss (0 without ``loss_fn``). The
    pooled accumulator sees exactly the batches :func:`evaluate` always gave it, so its
    numbers do not depend on ``per_take``."""
    was_training = model.training
    model.eval()
    std = torch.as_tensor(ds.std)
    pooled, takes = MetricAccumulator(std), {}
    take_of = window_takes(ds) if per_take else None  # (M,)
    total, n, start = 0.0, 0, 0
    for b in ds.iter_batches(batch_size, shuffle=False):  # windows in order: ds[start:stop]
        B = len(b["t"])
        b = to_device(b, device)
        out = model(b)
        if loss_fn is not None:
            total += float(loss_fn(out, b).total) * B
            n += B
        pooled.add(out, b)
        if take_of is not None:
            k = take_of[start : start + B]  # (B,) take of each window
            # a take's windows are consecutive (frames ascend, a take's frames are one range):
            # the batch splits into a few runs of one take each, added as slices (views)
            cuts = [0, *(np.flatnonzero(np.diff(k)) + 1).tolist(), B]
            for a, z in itertools.pairwise(cuts):
                acc = takes.setdefault(int(k[a]), MetricAccumulator(std))
                acc.add({key: v[a:z] for key, v in out.items()},
                        {key: v[a:z] for key, v in b.items()})  # fmt: skip
        start += B
    model.train(was_training)
    return pooled, takes, total / max(n, 1)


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
    pooled, _, loss = _accumulate(model, ds, batch_size, device, loss_fn)
    res = pooled.result()
    return {"loss": loss, **res} if loss_fn is not None else res


def evaluate_with_takes(
    model: torch.nn.Module, ds, batch_size: int = 256, device: str | torch.device = "cpu"
) -> tuple[dict[str, float], dict[int, dict[str, float]]]:
    """:func:`evaluate` and :func:`evaluate_per_take` from one forward pass over ``ds``."""
    pooled, takes, _ = _accumulate(model, ds, batch_size, device, per_take=True)
    return pooled.result(), {k: takes[k].result() for k in sorted(takes)}


def evaluate_per_take(
    model: torch.nn.Module, ds, batch_size: int = 256, device: str | torch.device = "cpu"
) -> dict[int, dict[str, float]]:
    """Take index -> the metrics of :func:`evaluate` over that take's windows of ``ds``, in
    one pass: a person's pooled score can hide a take where the model is under a floor."""
    return evaluate_with_takes(model, ds, batch_size, device)[1]


def take_rows(ds, per_take: dict[int, dict[str, float]]) -> list[dict]:
    """``per_take`` (:func:`evaluate_per_take` on ``ds``) as rows ``{take, windows, **metrics}``
    in take order, ``take`` the take's id: what ``metrics.json`` and ``per_take.csv`` hold."""
    n, takes = windows_per_take(ds), ds.store.meta.takes
    return [{"take": takes[k]["take_id"], "windows": n[k], **m} for k, m in per_take.items()]
