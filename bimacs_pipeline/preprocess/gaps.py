"""Gap filling: short runs of missing frames between two valid frames, linearly interpolated.

A gap is a maximal run of invalid frames (``valid`` False or a non-finite box) of one instance.
A gap with a valid frame on both sides and at most ``max_gap`` frames is filled per box
coordinate by linear interpolation between the two neighbouring valid boxes, and its frames
become valid. Longer gaps and leading/trailing gaps (no valid frame before/after) stay missing
(``valid`` False, NaN box). ``certainty`` stays NaN in filled frames (nothing was detected
there), and the file relations are kept: they have no relation of the filled instance in those
frames, as in the files (``keep_file_relations=False`` drops them instead).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.ingest.takearrays import TakeArrays


def seconds_to_frames(seconds: float, fps: float) -> int:
    """``seconds * fps`` rounded half up (0.5 s: 15 frames at 30 fps, 8 at 15 fps)."""
    return int(np.floor(seconds * fps + 0.5))


@dataclass(frozen=True)
class GapConfig:
    """Settings of :func:`fill_gaps`."""

    #: 0.5 s = 15 frames at 30 fps: a dropout this short is an occlusion or a missed detection
    #: of an object that keeps moving smoothly; a straight line is a safe guess. The real ZED
    #: whisk dropouts are 1-2 frames; longer gaps are left for the model's validity mask.
    max_gap_s: float = 0.5
    keep_file_relations: bool = True


def gap_table(invalid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (frame, node) of a (T, N) bool ``invalid`` array: the previous valid frame (-1 when
    none), the next valid frame (T when none), and whether the frame starts a gap."""
    T = invalid.shape[0]
    t = np.broadcast_to(np.arange(T)[:, None], invalid.shape)
    prev = np.maximum.accumulate(np.where(invalid, -1, t), axis=0)
    nxt = np.minimum.accumulate(np.where(invalid, T, t)[::-1], axis=0)[::-1]
    starts = invalid.copy()
    starts[1:] &= ~invalid[:-1]
    return prev, nxt, starts


def fill_gaps(take: TakeArrays, cfg: GapConfig = GapConfig()) -> TakeArrays:
    """Interpolate the gaps of at most ``round(max_gap_s * fps)`` frames; see the module doc."""
    max_gap = seconds_to_frames(cfg.max_gap_s, take.fps)
    T = take.n_frames
    invalid = ~(take.valid & np.isfinite(take.boxes).all(axis=-1))  # (T, N)
    prev, nxt, starts = gap_table(invalid)
    inner = (prev >= 0) & (nxt < T)
    length = nxt - prev - 1
    fill = invalid & inner & (length <= max_gap)  # (T, N)

    t = np.arange(T)[:, None]
    p, n = np.clip(prev, 0, T - 1), np.clip(nxt, 0, T - 1)
    w = np.where(fill, (t - p) / np.maximum(n - p, 1), 0.0)[..., None]  # (T, N, 1)
    b_prev = np.take_along_axis(take.boxes, p[..., None], axis=0)
    b_next = np.take_along_axis(take.boxes, n[..., None], axis=0)
    with np.errstate(invalid="ignore"):  # NaN neighbours of unfilled frames, discarded below
        interp = b_prev + w * (b_next - b_prev)
    boxes = np.where(fill[..., None], interp, take.boxes)
    valid = ~invalid | fill  # a 'valid' frame with a non-finite box counts as missing

    s = starts
    n_filled, f_filled = int((s & fill).sum()), int(fill.sum())
    long_ = invalid & inner & (length > max_gap)
    edge = invalid & ~inner
    n_long, f_long = int((s & long_).sum()), int(long_.sum())
    n_edge, f_edge = int((s & edge).sum()), int(edge.sum())
    relations = take.relations if cfg.keep_file_relations else None
    out = take.copy(boxes=boxes, valid=valid, relations=relations)
    out.history.append(
        f"gaps: filled {n_filled} gaps ({f_filled} frames) of <= {max_gap} frames; left "
        f"{n_long} longer gaps ({f_long} frames) and {n_edge} leading/trailing gaps "
        f"({f_edge} frames) missing" + ("" if cfg.keep_file_relations else "; relations dropped")
    )
    return out
