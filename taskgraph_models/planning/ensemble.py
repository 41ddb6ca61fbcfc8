"""Action chunking with temporal ensembles (paper section IV-C; Zhao et al. 2023, ACT).

At every step t the decoder predicts a chunk of P future outputs covering steps t+1..t+P:
actions and objects (probability vectors over the vocabulary) and motions (N object positions).
A target step s is therefore covered by up to P predictions, made at steps s-P..s-1. They are
reconciled by a weighted average with exponential decay that favours OLDER predictions:

    w_i = exp(-k i),  i = 0 for the oldest valid prediction covering s, 1 for the next, ...
    x_s = sum_i w_i x_s^(i) / sum_i w_i                 (ACT, "temporal ensemble")

``i`` counts only the valid predictions (those that were added and whose mask entry is True),
oldest first, exactly as ACT ranks only the populated predictions of its buffer. The weights
are normalised over the valid predictions, so a probability vector stays normalised.

Validity is an explicit boolean mask, never a test for zeros: a motion coordinate or a
probability can legitimately be 0. A mask may cover a prefix of the value's trailing shape,
e.g. values (P, N, 3) with a per-object mask (P, N).

Usage::

    ens = TemporalEnsemble(P=10, k=0.01)  # ACT's default k
    ens.add(t, probs)  # probs: (P, C), row j is the prediction for step t+1+j
    p, ok = ens.get(t + 1)  # (C,), bool
    motion = TemporalEnsemble(P=10, value_shape=(N, 3))
    motion.add(t, xyz, valid=mask)  # xyz (P, N, 3), mask (P, N)
    x, ok = motion.get(t + 1)  # (N, 3) with NaN where invalid, ok: (N,) bool
"""

from __future__ import annotations

import numpy as np

#: ACT's decay constant: with k = 0.01 the weights decay slowly, so every overlapping
#: prediction contributes almost equally and the oldest slightly more.
ACT_K = 0.01


class TemporalEnsemble:
    """Ring buffer of the last P chunk predictions, reconciled per target step.

    Args:
        P: prediction horizon (chunk length); a prediction made at step t covers t+1..t+P.
        k: decay constant of the weights w_i = exp(-k i), i = 0 the oldest valid prediction.
            Larger k trusts older predictions more; k = 0 is a plain mean. ACT uses 0.01.
        value_shape: trailing shape of one step's value, e.g. (C,) for probabilities over C
            classes or (N, 3) for N object positions. None: taken from the first ``add``.
        probabilities: the values are probability vectors over the last axis; ``add`` checks
            that valid rows are non-negative and sum to 1, ``get`` renormalises the average.
        fill: value returned where no valid prediction covers an entry.

    The buffer holds values ``(P, P, *value_shape)`` indexed by (slot of the origin step
    t mod P, offset j = s - t - 1) and a mask ``(P, P, *mask_shape)``; ``get`` gathers the P
    candidates for a step with one fancy index, no Python loop over past predictions.
    """

    def __init__(
        self,
        P: int,
        k: float = ACT_K,
        value_shape: tuple[int, ...] | None = None,
        probabilities: bool = False,
        fill: float = np.nan,
    ) -> None:
        if P < 1:
            raise ValueError(f"P must be >= 1, got {P}")
        if k < 0:
            raise ValueError(f"k must be >= 0 (older predictions weighted higher), got {k}")
        self.P, self.k, self.probabilities, self.fill = int(P), float(k), probabilities, fill
        self.value_shape = None if value_shape is None else tuple(value_shape)
        self._values: np.ndarray | None = None  # (P, P, *value_shape)
        self._mask: np.ndarray | None = None  # (P, P, *mask_shape)
        self.reset()

    def reset(self) -> None:
        """Forget every prediction (start of a new episode); keeps the shapes."""
        self._origin = np.full(self.P, np.iinfo(np.int64).min, dtype=np.int64)  # (P,) step t
        self._last: int | None = None
        if self._values is not None:
            self._values[:] = 0.0
            self._mask[:] = False

    def _allocate(self, values: np.ndarray, valid: np.ndarray) -> None:
        if self.value_shape is None:
            self.value_shape = values.shape[1:]
        self._values = np.zeros((self.P, self.P, *self.value_shape))
        self._mask = np.zeros((self.P, self.P, *valid.shape[1:]), dtype=bool)

    def add(self, step: int, values: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Record the chunk predicted at ``step``: row j is the prediction for step+1+j.

        Args:
            step: the step t the prediction was made at; strictly increasing between calls
                (steps may be skipped).
            values: ``(P, *value_shape)``.
            valid: boolean ``(P, *mask_shape)`` where ``mask_shape`` is a prefix of
                ``value_shape`` (e.g. (P,) or (P, N) for values (P, N, 3)); None: all valid.
        """
        values = np.asarray(values, dtype=float)
        valid = np.ones(values.shape[:1], bool) if valid is None else np.asarray(valid)
        if valid.dtype != bool:
            raise TypeError(f"valid must be a boolean mask, got dtype {valid.dtype}")
        if values.shape[0] != self.P or valid.shape != values.shape[: valid.ndim]:
            raise ValueError(
                f"values {values.shape} must be (P={self.P}, ...) and valid {valid.shape} a "
                "prefix of its shape"
            )
        if self.value_shape is not None and values.shape[1:] != self.value_shape:
            raise ValueError(f"values {values.shape[1:]} per step, expected {self.value_shape}")
        if self._last is not None and step <= self._last:
            raise ValueError(f"steps must increase: got {step} after {self._last}")
        if self.probabilities:
            rows = values[valid]  # (n_valid, ..., C) after broadcasting the mask's prefix
            if np.any(rows < 0) or not np.allclose(rows.sum(-1), 1.0, atol=1e-6):
                raise ValueError("valid probability rows must be non-negative and sum to 1")
        if self._values is None:
            self._allocate(values, valid)
        elif valid.shape[1:] != self._mask.shape[2:]:
            raise ValueError(f"valid {valid.shape[1:]} per step, expected {self._mask.shape[2:]}")
        slot = step % self.P
        self._values[slot], self._mask[slot], self._origin[slot] = values, valid, step
        self._last = step

    def _candidates(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Mask ``(P, *mask_shape)`` and values ``(P, *value_shape)`` of the predictions
        covering ``step``, oldest first (row i: made at step - P + i)."""
        if self._values is None:
            raise RuntimeError("get() before any add(): the value shape is unknown")
        i = np.arange(self.P)
        origins = step - self.P + i  # (P,) oldest first: made at s-P, ..., s-1
        slots, offsets = origins % self.P, self.P - 1 - i  # offset j = s - t - 1
        present = self._origin[slots] == origins  # (P,) that prediction is still buffered
        mask = self._mask[slots, offsets]  # (P, *mask_shape), a copy
        mask &= present.reshape(-1, *([1] * (mask.ndim - 1)))
        return mask, self._values[slots, offsets]

    def weights(self, step: int) -> np.ndarray:
        """Normalised weights ``(P, *mask_shape)`` of the predictions covering ``step``, oldest
        first (row i: made at step - P + i); 0 for missing or invalid ones."""
        return self._weights(self._candidates(step)[0])

    def _weights(self, mask: np.ndarray) -> np.ndarray:
        rank = np.cumsum(mask, axis=0) - 1  # (P, *mask_shape): i among the valid, oldest = 0
        w = np.where(mask, np.exp(-self.k * rank), 0.0)
        total = w.sum(axis=0, keepdims=True)
        return np.divide(w, total, out=np.zeros_like(w), where=total > 0)

    def get(self, step: int) -> tuple[np.ndarray, bool | np.ndarray]:
        """The ensembled value for target ``step`` and whether any valid prediction covers it.

        Returns:
            value: ``value_shape``; ``fill`` where nothing valid covers an entry.
            valid: a bool for a per-step mask ``(P,)``, else an array of ``mask_shape``.
        """
        mask, vals = self._candidates(step)
        w = self._weights(mask)  # (P, *mask_shape)
        w = w.reshape(w.shape + (1,) * (vals.ndim - w.ndim))  # broadcast over the value dims
        value = (w * np.where(w > 0, vals, 0.0)).sum(axis=0)  # (*value_shape)
        ok = mask.any(axis=0)  # (*mask_shape)
        covered = np.broadcast_to(ok.reshape(ok.shape + (1,) * (value.ndim - ok.ndim)),
                                  value.shape)  # fmt: skip
        if self.probabilities:  # already normalised up to rounding; make it exact
            total = value.sum(axis=-1, keepdims=True)
            value = np.divide(value, total, out=np.zeros_like(value), where=total > 0)
        value = np.where(covered, value, self.fill)
        return value, (bool(ok) if ok.ndim == 0 else ok)
