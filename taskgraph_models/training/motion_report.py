"""Where the motion RMSE is lost: how far, and which way, a model's predicted displacement is off.

The motion metric (``motion_rmse_m``) pools every (sample, node, prediction step) whose future
frame tracks the node. Hold position scores it with zero displacement, so a model gains on that
floor only by predicting the displacement ``y = x_{t+p} - x_t`` well. :func:`motion_report`
splits its error into the two ways it can miss, on the predicted displacement ``d = x̂_{t+p} -
x_t`` (metres, the same entries and the same current position ``x_t`` as the metric and the
hold floor):

* *how far*: ``scale``, the least-squares gain ``<y, d> / <d, d>`` that would fit ``d`` to
  ``y`` (above 1: the model moves too little; below 1: too much), and ``length_ratio``,
  ``mean |d| / mean |y|``;
* *which way*: ``cosine``, ``<y, d> / (|y| |d|)`` pooled over the entries (1: every
  displacement points the right way, up to scale);
* ``rmse_best_scale_m``: the RMSE with ``d`` scaled by ``scale``, a bound of what any one
  calibration factor gives, chosen on these very entries (``rmse_m`` when ``scale`` = 1).
  It is ``hold_m * sqrt(1 - cosine**2)``: whatever the length, a model is at best
  ``sqrt(1 - cosine**2)`` times hold position, so 0.6x hold needs a cosine of 0.8 or more.

Rows: every entry (``group`` = ``all``, ``step`` = 0), then per prediction step p = 1..P, then
the hand nodes and the object nodes (``step`` = 0). ``rmse_m`` of the first row is the
metric's ``motion_rmse_m`` and ``hold_m`` the hold-position floor's (tested).
"""

from __future__ import annotations

import numpy as np
import torch

from taskgraph_models.device import to_device

#: the hand nodes' object names (``group`` = ``hands``)
HANDS = ("left_hand", "right_hand")
#: the fields of a report row, in table order
FIELDS = ("entries", "hold_m", "rmse_m", "x_hold", "scale", "length_ratio", "cosine",
          "rmse_best_scale_m")  # fmt: skip


def report_from(y: np.ndarray, d: np.ndarray) -> dict[str, float]:
    """The report (module docstring) of true displacements ``y`` (E, 3) and predicted ``d``
    (E, 3), in metres."""
    E = len(y)
    if not E:
        return {f: float("nan") for f in FIELDS} | {"entries": 0.0}
    yy, dd, yd = float((y * y).sum()), float((d * d).sum()), float((y * d).sum())
    err = float(((y - d) ** 2).sum())
    hold = (yy / E) ** 0.5
    scale = yd / dd if dd > 0 else float("nan")
    best = max(yy - yd * yd / dd, 0.0) if dd > 0 else yy  # sum |y - scale d|^2 at the best scale
    ny = float(np.linalg.norm(y, axis=-1).mean())
    return {
        "entries": float(E),
        "hold_m": hold,
        "rmse_m": (err / E) ** 0.5,
        "x_hold": (err / yy) ** 0.5 if yy > 0 else float("nan"),
        "scale": scale,
        "length_ratio": float(np.linalg.norm(d, axis=-1).mean()) / ny if ny > 0 else float("nan"),
        "cosine": yd / (yy * dd) ** 0.5 if yy > 0 and dd > 0 else float("nan"),
        "rmse_best_scale_m": (best / E) ** 0.5,
    }


@torch.no_grad()
def motion_report(
    model: torch.nn.Module, ds, batch_size: int = 256, device: str | torch.device = "cpu"
) -> list[dict[str, float | int | str]]:
    """:func:`report_from` of ``model``'s motion over every sample of ``ds`` (a
    ``GraphWindows``), in eval mode: rows ``{"group", "step", **fields}`` (module docstring)."""
    was_training = model.training
    model.eval()
    std = torch.as_tensor(ds.std, dtype=torch.float32)  # (3,) metres per standardised unit
    names = ds.store.meta.vocabulary["objects"]
    hand_ids = torch.tensor([names.index(h) for h in HANDS if h in names], dtype=torch.int64)
    ys, ds_, steps, hands = [], [], [], []
    for b in ds.iter_batches(batch_size, shuffle=False):
        out = model(to_device(b, device))
        now = b["pos"][:, :, -1, None]  # (B, N, 1, 3) x_t, standardised, as the hold floor
        m = b["motion_mask"]  # (B, N, P)
        y = (b["motion"] - now) * std  # (B, N, P, 3) metres
        d = (out["motion"].float().cpu() - now) * std
        ys.append(y[m])  # (E, 3)
        ds_.append(d[m])
        steps.append(torch.arange(1, ds.spec.P + 1).expand_as(m)[m])  # (E,)
        is_hand = torch.isin(b["node_object"], hand_ids)[:, :, None].expand_as(m)  # (B, N, P)
        hands.append(is_hand[m])
    model.train(was_training)
    y, d = torch.cat(ys).double().numpy(), torch.cat(ds_).double().numpy()
    step, hand = torch.cat(steps).numpy(), torch.cat(hands).numpy()
    parts = [("all", 0, np.ones(len(y), bool))]
    parts += [("all", p, step == p) for p in range(1, ds.spec.P + 1)]
    parts += [("hands", 0, hand), ("objects", 0, ~hand)]
    return [{"group": g, "step": p, **report_from(y[k], d[k])} for g, p, k in parts]
