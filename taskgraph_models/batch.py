"""The model's batch, declared once: every key with its shape, dtype and meaning, and the
window arithmetic that the offline windows (:class:`taskgraph_models.data.GraphWindows`) and the
online builder (:class:`taskgraph_models.planning.online.OnlineGraphBuilder`) share.

B samples, N (padded) nodes, H history steps S frames apart, P prediction steps ``stride``
frames apart, n_past action segments per hand, 2 hands. ``INPUTS`` is what the models read (the
online builder produces exactly these); ``TARGETS`` what the loss, the metrics and the floors
read. Object classes are ``object_class``: an object id, ``n_objects`` for "no object" (idle)
and ``IGNORE`` where the frame is unlabelled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

IGNORE = -1


@dataclass(frozen=True)
class Field:
    shape: tuple[str, ...]
    dtype: torch.dtype
    meaning: str


INPUTS: dict[str, Field] = {
    "node_object": Field(("B", "N"), torch.int64, "object id per node, -1 padding"),
    "node_mask": Field(("B", "N"), torch.bool, "real node (False: padding)"),
    "task": Field(("B",), torch.int64, "task id u"),
    "pos": Field(("B", "N", "H", "3"), torch.float32, "standardised box centre per step"),
    "pos_valid": Field(("B", "N", "H"), torch.bool, "node detected at the step"),
    "edges": Field(("B", "N", "N", "H"), torch.int32, "16-bit relation mask (v, w) per step"),
    "hist_frames": Field(("B", "H"), torch.int64, "frame of each history step (clamped at 0)"),
    "hist_mask": Field(("B", "H"), torch.bool, "history step within the take"),
    "t": Field(("B",), torch.int64, "current frame within the take"),
    "action": Field(("B", "2"), torch.int64, "a_t per hand, -1 unlabelled"),
    "object": Field(("B", "2"), torch.int64, "o_t class per hand"),
    "horizon_mask": Field(("B", "P"), torch.bool, "prediction step within the take"),
    "past_action": Field(("B", "2", "n_past"), torch.int64, "executed segments, oldest first"),
    "past_object": Field(("B", "2", "n_past"), torch.int64, "their object classes"),
    "past_start": Field(("B", "2", "n_past"), torch.int64, "their start frames"),
    "past_mask": Field(("B", "2", "n_past"), torch.bool, "segment exists"),
}
TARGETS: dict[str, Field] = {
    "next_action": Field(("B", "2"), torch.int64, "a_{t+stride}"),
    "next_object": Field(("B", "2"), torch.int64, "o_{t+stride}"),
    "future_action": Field(("B", "2"), torch.int64, "a_F: the next different segment's action"),
    "future_object": Field(("B", "2"), torch.int64, "o_F"),
    "horizon_action": Field(("B", "2", "P"), torch.int64, "a_{t+1:t+P}"),
    "horizon_object": Field(("B", "2", "P"), torch.int64, "o_{t+1:t+P}"),
    "motion": Field(("B", "N", "P", "3"), torch.float32, "standardised centres x_{t+1:t+P}"),
    "motion_mask": Field(("B", "N", "P"), torch.bool, "node detected at the prediction step"),
}


def object_class(obj: np.ndarray, act: np.ndarray, n_objects: int) -> np.ndarray:
    """Object ids -> target classes: ``n_objects`` = no object; IGNORE where unlabelled."""
    return np.where(act < 0, IGNORE, np.where(obj >= 0, obj, n_objects))


def history_steps(t: np.ndarray, H: int, S: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``t - (H-1)S, ..., t`` of each sample (B,) -> (clamped frames (B, H), in-take
    mask (B, H)); frames before the take's start are clamped to frame 0."""
    th = np.asarray(t)[..., None] + (np.arange(H) - (H - 1)) * S  # (B, H)
    return np.maximum(th, 0), th >= 0


def check(batch: dict[str, Tensor], fields: dict[str, Field] = INPUTS) -> list[str]:
    """Every way ``batch`` departs from the declaration (missing keys, dtypes, ranks, sizes
    that disagree between keys); empty when it conforms."""
    problems, sizes = [], {"2": 2, "3": 3}
    for key, f in fields.items():
        if key not in batch:
            problems.append(f"{key}: missing")
            continue
        v = batch[key]
        if v.dtype != f.dtype:
            problems.append(f"{key}: dtype {v.dtype}, declared {f.dtype}")
        if v.dim() != len(f.shape):
            problems.append(f"{key}: shape {tuple(v.shape)}, declared {f.shape}")
            continue
        for name, n in zip(f.shape, v.shape):
            if sizes.setdefault(name, n) != n:
                problems.append(f"{key}: {name} = {n}, elsewhere {sizes[name]}")
    return problems
