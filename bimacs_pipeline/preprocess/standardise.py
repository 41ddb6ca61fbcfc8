"""Standardisation of box centres per canonical axis, fitted on the training split only.

``Standardiser.fit(train_takes)`` pools the centres of every valid, finite node in every frame
of the given takes and keeps their per-axis mean and (population) standard deviation, floored
at ``min_std``. ``Moments`` are the per-take sufficient statistics (count, mean, sum of squared
deviations) that ``bimacs build-graphs`` computes once per take and pools per fold
(:meth:`Standardiser.pooled`, Chan's parallel update: no E[x^2] - E[x]^2 cancellation). This is
the toolkit's one standardisation: the shards' ``normalisation`` statistics are its
``to_dict()``, and the data windows, the online graph builder and the planner apply and invert
it through this class. ``transform`` / ``inverse`` map (..., 3) coordinates (numpy arrays or torch
tensors: the result has the input's type, dtype and device); ``transform_boxes`` /
``inverse_boxes`` do the same for (..., 6) boxes ``[x0, x1, y0, y1, z0, z1]``. The parameters
are plain floats, so ``to_dict()`` is JSON-serialisable and ``from_dict(to_dict())`` is exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bimacs_pipeline.ingest.takearrays import TakeArrays

#: 1 mm: a floor far below any real spread of the centres (centimetres to decimetres per axis)
#: that keeps a degenerate axis (every object at one height) from dividing by zero.
MIN_STD = 1e-3
_BOX_AXIS = np.array([0, 0, 1, 1, 2, 2])  # box coordinate -> canonical axis


@dataclass(frozen=True)
class Moments:
    """Per-axis count, mean and sum of squared deviations of a set of centres (3,) each."""

    n: int
    mean: np.ndarray
    m2: np.ndarray

    @classmethod
    def of(cls, xyz: np.ndarray) -> Moments:
        """Of (M, 3) centres (already filtered to the valid ones)."""
        x = np.asarray(xyz, np.float64).reshape(-1, 3)
        if not len(x):
            return cls(0, np.zeros(3), np.zeros(3))
        mean = x.mean(0)
        return cls(len(x), mean, ((x - mean) ** 2).sum(0))

    def __add__(self, other: Moments) -> Moments:
        n = self.n + other.n
        if n == 0:
            return self
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.n / n)
        return Moments(n, mean, self.m2 + other.m2 + delta**2 * (self.n * other.n / n))


@dataclass(frozen=True)
class Standardiser:
    """``(xyz - mean) / std`` per canonical axis; mean and std are (3,) in metres."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ValueError("mean and std must have 3 entries (x, y, z)")
        if not all(s > 0 for s in self.std):
            raise ValueError(f"std must be > 0, got {self.std}")
        object.__setattr__(self, "mean", tuple(float(m) for m in self.mean))
        object.__setattr__(self, "std", tuple(float(s) for s in self.std))

    @classmethod
    def fit(cls, takes: Sequence[TakeArrays], min_std: float = MIN_STD) -> Standardiser:
        """Fit on the valid node centres of ``takes`` (pass the training takes only)."""
        parts = []
        for take in takes:
            ok = take.valid & np.isfinite(take.boxes).all(axis=-1)
            parts.append(Moments.of(take.centres()[ok]))  # (M, 3) centres
        return cls.pooled(parts, min_std)

    @classmethod
    def pooled(cls, parts: Sequence[Moments], min_std: float = MIN_STD) -> Standardiser:
        """From per-take moments (pass the training takes' only)."""
        total = sum(parts, Moments(0, np.zeros(3), np.zeros(3)))
        if total.n == 0:
            raise ValueError("no valid node in the given takes: cannot fit a Standardiser")
        std = np.maximum(np.sqrt(total.m2 / total.n), min_std)
        return cls(mean=tuple(total.mean), std=tuple(std))  # type: ignore[arg-type]

    def _params(self, like: Any, axis: np.ndarray | None = None) -> tuple[Any, Any]:
        mean, std = np.asarray(self.mean), np.asarray(self.std)
        if axis is not None:
            mean, std = mean[axis], std[axis]
        if type(like).__module__.startswith("torch"):
            import torch

            return (
                torch.as_tensor(mean, dtype=like.dtype, device=like.device),
                torch.as_tensor(std, dtype=like.dtype, device=like.device),
            )
        dtype = np.asarray(like).dtype
        dtype = dtype if np.issubdtype(dtype, np.floating) else np.float64
        return mean.astype(dtype), std.astype(dtype)

    def transform(self, xyz: Any) -> Any:
        """(..., 3) canonical metres -> standardised units."""
        mean, std = self._params(xyz)
        return (xyz - mean) / std

    def inverse(self, xyz: Any) -> Any:
        """(..., 3) standardised units -> canonical metres."""
        mean, std = self._params(xyz)
        return xyz * std + mean

    def transform_boxes(self, boxes: Any) -> Any:
        """(..., 6) boxes ``[x0, x1, y0, y1, z0, z1]`` -> standardised units."""
        mean, std = self._params(boxes, _BOX_AXIS)
        return (boxes - mean) / std

    def inverse_boxes(self, boxes: Any) -> Any:
        """Inverse of :meth:`transform_boxes`."""
        mean, std = self._params(boxes, _BOX_AXIS)
        return boxes * std + mean

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-serialisable parameters."""
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict[str, Sequence[float]]) -> Standardiser:
        return cls(mean=tuple(d["mean"]), std=tuple(d["std"]))  # type: ignore[arg-type]
