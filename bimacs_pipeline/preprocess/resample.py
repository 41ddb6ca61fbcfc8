"""Temporal resampling: to a common frame rate, and speed-factor augmentation.

Source frame i covers the time interval ``[i / fps, (i + 1) / fps)``; a take of T frames lasts
``T / fps`` seconds. A new grid of ``round(duration * new_fps)`` frames at times ``j / new_fps``
is read at the source position ``u_j = j * step`` (``step = fps / new_fps`` source frames per new
frame; ``resample_speed`` uses ``step = factor`` at an unchanged fps). Per new frame, with
``lo = floor(u)``, ``hi = min(lo + 1, T - 1)`` (the last frame is held past the end):

- boxes: linear interpolation between ``lo`` and ``hi``; valid only where both are valid (only
  ``lo`` when ``u`` falls on a source frame);
- labels (``action``, ``object_``, ``target``): those of ``lo``, the frame whose interval
  contains the new time, so that every label comes from a real frame and the label order is kept;
- certainty: the nearest source frame (``floor(u + 0.5)``);
- ``relations``: None (their dynamic part depends on the frame spacing; recompute them);
  ``fps``: updated.

An unchanged rate (or factor 1) returns the same arrays and keeps the relations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.ingest.takearrays import TakeArrays


@dataclass(frozen=True)
class ResampleConfig:
    """Settings of :func:`resample`."""

    #: 30 fps: the rate of every real recording and of most KIT/synthetic takes; the 15 fps
    #: takes are brought up to it so that H past frames sampled every S-th frame mean the same
    #: time span for every take.
    target_fps: float = 30.0


def _same(a: float, b: float) -> bool:
    return bool(np.isclose(a, b, rtol=0.0, atol=1e-9))


def resample_grid(take: TakeArrays, step: float, n_new: int, fps: float) -> TakeArrays:
    """``take`` read at source positions ``j * step`` for j < ``n_new``, labelled ``fps``."""
    T = take.n_frames
    if T == 0 or n_new <= 0:
        raise ValueError(f"cannot resample {take.take_id}: {T} frames -> {n_new}")
    u = np.arange(n_new, dtype=np.float64) * step
    lo = np.minimum(np.floor(u).astype(np.int64), T - 1)
    hi = np.minimum(lo + 1, T - 1)
    w = np.where(hi > lo, u - lo, 0.0)
    nearest = np.minimum(np.floor(u + 0.5).astype(np.int64), T - 1)

    ok = take.valid & np.isfinite(take.boxes).all(axis=-1)  # (T, N)
    exact = (w == 0.0)[:, None]
    valid = ok[lo] & (ok[hi] | exact)  # (n_new, N)
    b_lo, b_hi = take.boxes[lo], take.boxes[hi]
    with np.errstate(invalid="ignore"):
        interp = b_lo + w[:, None, None] * (np.where(exact[..., None], 0.0, b_hi) - b_lo)
    boxes = np.where(valid[..., None], interp, np.nan)
    return take.copy(
        fps=float(fps),
        boxes=boxes,
        valid=valid,
        certainty=take.certainty[nearest],
        action=take.action[lo],
        object_=take.object_[lo],
        target=take.target[lo],
        relations=None,
    )


def resample(take: TakeArrays, cfg: ResampleConfig = ResampleConfig()) -> TakeArrays:
    """Bring ``take`` to ``cfg.target_fps`` (duration kept: 15 -> 30 fps doubles the frames)."""
    if cfg.target_fps <= 0:
        raise ValueError(f"target_fps must be > 0, got {cfg.target_fps}")
    if _same(take.fps, cfg.target_fps):
        out = take.copy()
        out.history.append(f"resample: already at {take.fps:g} fps, unchanged")
        return out
    n_new = int(np.floor(take.n_frames * cfg.target_fps / take.fps + 0.5))
    out = resample_grid(take, take.fps / cfg.target_fps, n_new, cfg.target_fps)
    out.history.append(
        f"resample: {take.fps:g} -> {cfg.target_fps:g} fps, {take.n_frames} -> {n_new} frames; "
        "relations dropped (recompute)"
    )
    return out


def resample_speed(take: TakeArrays, factor: float) -> TakeArrays:
    """Speed augmentation: the demonstration played ``factor`` times as fast at the same fps
    (1.25: 25% faster, ``round(T / 1.25)`` frames; 0.8: slower, more frames)."""
    if factor <= 0:
        raise ValueError(f"speed factor must be > 0, got {factor}")
    if _same(factor, 1.0):
        out = take.copy()
        out.history.append("speed: x1, unchanged")
        return out
    n_new = max(1, int(np.floor(take.n_frames / factor + 0.5)))
    out = resample_grid(take, factor, n_new, take.fps)
    out.history.append(
        f"speed: x{factor:g} ({'faster' if factor > 1 else 'slower'}), {take.n_frames} -> "
        f"{n_new} frames at {take.fps:g} fps; relations dropped (recompute)"
    )
    return out
