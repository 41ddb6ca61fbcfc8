"""Where a_{t+1} and o_{t+1} are lost: the label's change at the next step, against its timing.

Repeating the current label scores a_{t+1} = 1 - (the switch rate), about 0.90 on the real
recordings, so a model beats that floor only by predicting switches, and only by being right
more often than not where it does. :func:`switch_report` splits the next-step accuracy of any
model (a bundle, an ensemble, a floor) into the two things it needs:

* *what comes next*: ``told_when``, the accuracy when the model is told at which entries the
  label changes (there it gives its most probable label other than the current one, elsewhere
  the current label). A value near 1 says the next label is known once the timing is;
* *when it comes*: ``auc``, how well the model's probability of a change,
  ``1 - p(current label)``, ranks the entries that change above those that do not (0.5 is
  chance); ``switch_recall`` and ``switch_precision``, how often its own argmax predicts a change
  where there is one, and how often a predicted change is one; and ``best_threshold``, the
  accuracy of changing to the most probable other label wherever the probability of a change is
  above a threshold, with the threshold chosen on these very entries: an upper bound of what any
  decision rule on that probability gets (it is at least ``repeat``, the threshold that never
  changes).

Entries are the labelled (hand, next step) pairs that :class:`~.metrics.MetricAccumulator` counts,
with the current label as the floors read it (unknown as class 0), so ``accuracy`` is the
metric's ``a_next`` / ``o_next`` and ``repeat`` the repeat-current floor's (tested).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.stats import rankdata

from taskgraph_models.batch import IGNORE
from taskgraph_models.device import to_device

#: metric -> (the batch's current label, the next-step output and label key)
SWITCH_TARGETS = {"a_next": ("action", "next_action"), "o_next": ("object", "next_object")}
#: the fields of a report, in table order
FIELDS = ("entries", "switch_rate", "accuracy", "repeat", "told_when", "auc", "switch_recall",
          "switch_precision", "best_threshold")  # fmt: skip


def auc(positive: np.ndarray, score: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for ``positive`` (ties count a half)."""
    n1 = int(positive.sum())
    n0 = len(positive) - n1
    if not n1 or not n0:
        return float("nan")
    r = rankdata(score)
    return float((r[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def best_threshold(switch: np.ndarray, right: np.ndarray, p_change: np.ndarray) -> float:
    """The best accuracy of "change the label where ``p_change`` (E,) is above a threshold",
    over every threshold, chosen on these entries: ``switch`` (E,) where the label does change,
    ``right`` (E,) where the label changed to would be the right one. Changing at the k entries
    most likely to change gains 1 where that is right and loses 1 where the label stays
    (repeating was right there); the best k that a threshold can cut (not inside a run of equal
    probabilities) bounds any rule on that probability. At least repeat-current (k = 0)."""
    order = np.argsort(-p_change, kind="stable")
    gain = np.cumsum(np.where(switch, right.astype(float), -1.0)[order])
    ranked = p_change[order]
    cuts = np.append(ranked[1:] != ranked[:-1], True)  # after entry i a threshold can cut
    best = max(float(gain[cuts].max()), 0.0) if len(gain) else 0.0
    return float(np.mean(~switch)) + best / max(len(switch), 1)


def report_from(current: np.ndarray, target: np.ndarray, prob: np.ndarray) -> dict[str, float]:
    """The report (module docstring) of entries with ``current`` (E,) and ``target`` (E,) labels
    and the model's next-step probabilities ``prob`` (E, C)."""
    E = len(target)
    if not E:
        return {f: float("nan") for f in FIELDS} | {"entries": 0.0}
    rows = np.arange(E)
    pred = prob.argmax(1)
    switch = target != current
    other = prob.copy()
    other[rows, current] = -np.inf
    best_other = other.argmax(1)  # (E,) the most probable label that is not the current one
    p_change = 1.0 - prob[rows, current]
    predicted = pred != current
    repeat = float(np.mean(~switch))
    return {
        "entries": float(E),
        "switch_rate": float(switch.mean()),
        "accuracy": float(np.mean(pred == target)),
        "repeat": repeat,
        "told_when": float(np.mean(np.where(switch, best_other == target, True))),
        "auc": auc(switch, p_change),
        "switch_recall": float(predicted[switch].mean()) if switch.any() else float("nan"),
        "switch_precision": float(switch[predicted].mean()) if predicted.any() else float("nan"),
        "best_threshold": best_threshold(switch, best_other == target, p_change),
    }


@torch.no_grad()
def switch_report(
    model: torch.nn.Module, ds, batch_size: int = 256, device: str | torch.device = "cpu"
) -> dict[str, dict[str, float]]:
    """:func:`report_from` for a_{t+1} and o_{t+1} of ``model`` over every sample of ``ds`` (a
    ``GraphWindows``), in eval mode; the model's outputs are read as logits (softmax)."""
    was_training = model.training
    model.eval()
    parts: dict[str, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {
        m: [] for m in SWITCH_TARGETS
    }
    for b in ds.iter_batches(batch_size, shuffle=False):
        out = model(to_device(b, device))
        for m, (cur, key) in SWITCH_TARGETS.items():
            target = b[key].cpu().reshape(-1)  # (B * 2,)
            keep = target != IGNORE
            current = b[cur].cpu().clamp_min(0).reshape(-1)  # as the floors read it
            prob = out[key].float().cpu().softmax(-1)
            prob = prob.reshape(-1, prob.shape[-1])  # (B * 2, C)
            parts[m].append((current[keep], target[keep], prob[keep]))
    model.train(was_training)
    res = {}
    for m, chunks in parts.items():
        current, target, prob = (torch.cat(x).numpy() for x in zip(*chunks))
        res[m] = report_from(current, target, prob)
    return res
