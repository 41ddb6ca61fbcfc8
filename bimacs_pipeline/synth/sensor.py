"""The synthetic detector: what the camera pipeline reports of the true boxes.

Applied to the noise-free boxes of :mod:`bimacs_pipeline.synth.kinematics`, in this order:

1. Gaussian noise on each of the six box corners (the subject's ``noise_mm``); the corners of an
   axis are re-sorted so that ``x0 <= x1``.
2. Rounding to 1/1000 mm, so that the values written are exactly the values the relations were
   computed on.
3. Dropouts: each object and frame starts a gap with probability ``dropout_rate``; the gap lasts
   0.07-0.3 s (2-9 frames at 30 fps); the object is missing from those frames' lists.
4. NaN boxes: each listed object and frame has all six coordinates NaN with probability
   ``nan_rate``.
5. ``past_bounding_box`` = the reported box ``round(fps / 3)`` frames earlier (10 at 30 fps,
   5 at 15 fps; about 333 ms as in KIT), clamped at frame 0; it is NaN where that box was.
6. Certainty: a per-track level in [0.95, 0.999] plus per-frame jitter, clipped to (0.8, 1].
7. List order: a fresh random permutation of the listed objects in every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Observation:
    """Detector output of one take, in canonical object order (index = scene object)."""

    boxes: np.ndarray  # (T, N, 6) mm, NaN where the detector failed
    past: np.ndarray  # (T, N, 6) mm
    present: np.ndarray  # (T, N) bool: listed in the frame's file
    certainty: np.ndarray  # (T, N)
    order: np.ndarray  # (T, N) int: canonical index of list position i; valid for i < count
    count: np.ndarray  # (T,) int: objects listed per frame
    past_offset: int  # frames between a box and its past box

    def positions(self) -> np.ndarray:
        """(T, N) list position of each canonical object (-1 where not listed)."""
        T, N = self.present.shape
        pos = np.full((T, N), -1, dtype=np.int64)
        rows = np.repeat(np.arange(T), N)
        cols = self.order.reshape(-1)
        rank = np.tile(np.arange(N), T)
        keep = rank < np.repeat(self.count, N)
        pos[rows[keep], cols[keep]] = rank[keep]
        return pos


def past_offset(fps: int) -> int:
    """Frames between a box and its ``past_bounding_box`` (about 333 ms)."""
    return round(fps / 3)


def observe(
    boxes: np.ndarray,
    fps: int,
    noise_mm: float,
    dropout_rate: float,
    nan_rate: float,
    rng: np.random.Generator,
) -> Observation:
    """Detector output for the true boxes (T, N, 6); see the module docstring for the steps."""
    T, N, _ = boxes.shape
    noisy = boxes + rng.normal(0.0, noise_mm, size=boxes.shape)
    lo, hi = (
        np.minimum(noisy[..., 0::2], noisy[..., 1::2]),
        np.maximum(noisy[..., 0::2], noisy[..., 1::2]),
    )
    noisy[..., 0::2], noisy[..., 1::2] = lo, hi
    noisy = np.round(noisy, 3)

    present = np.ones((T, N), dtype=bool)
    starts = np.argwhere(rng.random((T, N)) < dropout_rate)
    lengths = rng.uniform(0.07, 0.3, size=len(starts))
    for (t, n), sec in zip(starts, lengths, strict=True):
        present[t : t + max(1, round(sec * fps)), n] = False

    nan = (rng.random((T, N)) < nan_rate) & present
    noisy[nan] = np.nan

    k = past_offset(fps)
    past = noisy[np.maximum(np.arange(T) - k, 0)]

    level = rng.uniform(0.95, 0.999, size=N)
    certainty = np.clip(level[None] + rng.normal(0.0, 0.008, size=(T, N)), 0.8001, 1.0)
    certainty = np.round(certainty, 4)

    keys = rng.random((T, N))
    keys[~present] = 2.0  # unlisted objects sort last
    order = np.argsort(keys, axis=1, kind="stable")
    return Observation(noisy, past, present, certainty, order, present.sum(axis=1), k)
