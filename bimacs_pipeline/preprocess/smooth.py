"""Small smoothing of the box trajectories, within each contiguous run of valid frames.

Every box coordinate of every instance is filtered along time, one contiguous valid run at a
time (a filter never reaches across a gap), with

- ``"savgol"``: a Savitzky-Golay filter, window ``window_s`` seconds (rounded to an odd number
  of frames), polynomial order ``polyorder``; the same values as
  ``scipy.signal.savgol_filter(run, window, polyorder, mode="interp")`` on each run (the run's
  ends are evaluated on the polynomial fitted to its first/last window);
- ``"gaussian"``: a Gaussian kernel, ``sigma_s`` seconds, truncated at ``truncate`` sigma; the
  same values as ``scipy.ndimage.gaussian_filter1d(run, sigma, mode="reflect")`` on each run;
- ``"none"``: unchanged.

Runs shorter than the window (Gaussian: ``2 * radius + 1`` frames) are left untouched. All runs
are filtered at once: each output frame is a weighted sum of gathered frames of its own run,
with the run's edge rows of the Savitzky-Golay matrix, or reflected indices for the Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.signal import savgol_coeffs

from bimacs_pipeline.ingest.takearrays import TakeArrays


@dataclass(frozen=True)
class SmoothConfig:
    """Settings of :func:`smooth`."""

    #: Savitzky-Golay keeps the velocity peaks of reaching motions better than a Gaussian of
    #: the same noise reduction, which matters for the motion-prediction targets.
    method: Literal["savgol", "gaussian", "none"] = "savgol"
    #: 0.3 s = 9 frames at 30 fps (5 at 15 fps): "a small smoothing" (paper, Sec. IV-A); it
    #: removes frame-to-frame box jitter and keeps movements of a few hundred milliseconds.
    window_s: float = 0.3
    polyorder: int = 2
    sigma_s: float = 0.05  # 1.5 frames at 30 fps
    truncate: float = 4.0  # as scipy.ndimage
    #: True: keep the relations read from the files. Smoothing moves boxes by about a
    #: millimetre (real takes), which flips few of the threshold relations, and the paper
    #: trains on the dataset's relations. False: relations=None, to be recomputed.
    keep_file_relations: bool = True


def savgol_window(window_s: float, fps: float, polyorder: int) -> int:
    """Odd window length in frames nearest ``window_s * fps`` (rounded half up), at least
    ``polyorder + 1``."""
    w = int(np.floor(window_s * fps + 0.5))
    w += 1 - w % 2
    least = polyorder + 1 + polyorder % 2  # smallest odd > polyorder
    return max(w, least)


def gaussian_kernel(sigma: float, truncate: float) -> np.ndarray:
    """The normalised kernel scipy.ndimage.gaussian_filter1d uses (order 0)."""
    radius = int(truncate * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    phi = np.exp(-0.5 / (sigma * sigma) * x * x)
    return phi / phi.sum()


def run_bounds(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a (T, N) bool array: per frame, the first frame and the exclusive end of the
    contiguous True run it lies in (meaningful where ``ok``)."""
    T = ok.shape[0]
    t = np.broadcast_to(np.arange(T)[:, None], ok.shape)
    before = np.zeros_like(ok)
    before[1:] = ok[:-1]
    after = np.zeros_like(ok)
    after[:-1] = ok[1:]
    start = np.maximum.accumulate(np.where(ok & ~before, t, -1), axis=0)
    end = np.minimum.accumulate(np.where(ok & ~after, t + 1, T + 1)[::-1], axis=0)[::-1]
    return start, end


def _gather_weights(
    method: str, cfg: SmoothConfig, fps: float, t: np.ndarray, s: np.ndarray, e: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Source frames (M, K) and weights (M, K) of each output frame t in run [s, e)."""
    if method == "savgol":
        w = savgol_window(cfg.window_s, fps, cfg.polyorder)
        rows = np.stack([savgol_coeffs(w, cfg.polyorder, pos=p, use="dot") for p in range(w)])
        ws = np.clip(t - w // 2, s, e - w)  # window start: centred, shifted inside the run
        return ws[:, None] + np.arange(w), rows[t - ws]
    g = gaussian_kernel(cfg.sigma_s * fps, cfg.truncate)
    r = len(g) // 2
    q = t[:, None] + np.arange(-r, r + 1)
    q = np.where(q < s[:, None], 2 * s[:, None] - 1 - q, q)  # scipy "reflect": d c b a | a b
    q = np.where(q >= e[:, None], 2 * e[:, None] - 1 - q, q)
    return q, np.broadcast_to(g, q.shape)


def window_frames(cfg: SmoothConfig, fps: float) -> int:
    """Filter length in frames: runs shorter than this are left untouched."""
    if cfg.method == "savgol":
        return savgol_window(cfg.window_s, fps, cfg.polyorder)
    return len(gaussian_kernel(cfg.sigma_s * fps, cfg.truncate))


def smooth(take: TakeArrays, cfg: SmoothConfig = SmoothConfig()) -> TakeArrays:
    """Smooth the boxes of ``take`` within each contiguous valid run; see the module doc."""
    if cfg.method not in ("savgol", "gaussian", "none"):
        raise ValueError(f"unknown smoothing method {cfg.method!r}")
    if cfg.method == "none":
        out = take.copy()
        out.history.append("smooth: none")
        return out
    ok = take.valid & np.isfinite(take.boxes).all(axis=-1)  # (T, N)
    start, end = run_bounds(ok)
    K = window_frames(cfg, take.fps)
    long_run = ok & (end - start >= K)
    t, n = np.nonzero(long_run)  # every output frame, all runs and nodes at once
    src, weights = _gather_weights(cfg.method, cfg, take.fps, t, start[t, n], end[t, n])
    values = np.einsum("mk,mkc->mc", weights, take.boxes[src, n[:, None]])  # (M, 6)
    boxes = take.boxes.copy()
    boxes[t, n] = values

    is_start = ok.copy()
    is_start[1:] &= ~ok[:-1]
    n_smoothed = int((is_start & long_run).sum())
    n_short = int((is_start & ~long_run).sum())
    change_mm = 1000.0 * float(np.abs(values - take.boxes[t, n]).mean()) if len(t) else 0.0
    what = (
        f"savgol {K} frames, polyorder {cfg.polyorder}"
        if cfg.method == "savgol"
        else (f"gaussian sigma {cfg.sigma_s * take.fps:.2f} frames, {K} taps")
    )
    relations = take.relations if cfg.keep_file_relations else None
    out = take.copy(boxes=boxes, relations=relations)
    out.history.append(
        f"smooth: {what}; {n_smoothed} runs smoothed, {n_short} runs shorter than the window "
        f"untouched; mean |change| {change_mm:.2f} mm; "
        + ("file relations kept" if cfg.keep_file_relations else "relations dropped (recompute)")
    )
    return out
