"""Outlier rejection: single-frame jumps of a box centre, marked missing (then gap-filled).

The ZED recordings have depth spikes: ``left_hand_1`` in every ``zed/subject_2`` take jumps
about 1.1 m away from the camera for single frames or short bursts, ``whisk_1`` flickers
0.2-0.35 m in depth. A frame is an outlier when its centre lies more than ``max_jump_m`` from
the running median of that instance's centre over ``window_s`` (per axis, over the valid
frames; invalid frames take the nearest valid value first so they never pull the median).
Outliers become invalid (NaN box), so the gap stage that follows interpolates them.
Geometry changes, so the file relations are dropped for the take unless
``keep_file_relations`` (the outlier frames' file relations are wrong anyway).

It runs by default on ZED takes only, with ``window_s = 2.0``
(``PreprocessConfig.by_profile``, :data:`~bimacs_pipeline.preprocess.pipeline.DEFAULT_BY_PROFILE`;
docs/preprocessing.md, "Per-source defaults"). Enable it for other camera-derived sources.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.preprocess.gaps import seconds_to_frames


@dataclass(frozen=True)
class OutlierConfig:
    """Settings of :func:`reject_outliers`."""

    window_s: float = 0.5  # median window: 15 frames at 30 fps; ZED bursts need 2 s (docs)
    max_jump_m: float = 0.15  # hands move < 2 m/s: 0.15 m from the local median is not motion
    keep_file_relations: bool = False


def outlier_mask(
    centres: np.ndarray, valid: np.ndarray, window: int, max_jump: float
) -> np.ndarray:
    """(T, N, 3) centres, (T, N) valid -> (T, N) bool, True where a valid frame is an outlier."""
    T = centres.shape[0]
    idx = np.where(valid, np.arange(T)[:, None], -1)  # (T, N)
    prev = np.maximum.accumulate(idx, axis=0)
    first = np.where(valid.any(0), valid.argmax(0), 0)  # (N,) first valid frame
    src = np.where(prev >= 0, prev, first[None])  # nearest earlier valid frame (or the first)
    filled = np.take_along_axis(centres, src[..., None], axis=0)  # (T, N, 3)
    filled = np.nan_to_num(filled)
    med = median_filter(filled, size=(max(window, 1), 1, 1), mode="nearest")  # (T, N, 3)
    dist = np.linalg.norm(filled - med, axis=-1)  # (T, N)
    return valid & (dist > max_jump)


def reject_outliers(take: TakeArrays, cfg: OutlierConfig = OutlierConfig()) -> TakeArrays:
    """Mark outlier frames invalid; see the module docstring."""
    window = seconds_to_frames(cfg.window_s, take.fps) | 1  # odd
    bad = outlier_mask(take.centres(), take.valid, window, cfg.max_jump_m)
    n = int(bad.sum())
    if n == 0:
        out = take.copy()
        out.history.append("outliers: none")
        return out
    boxes = np.where(bad[..., None], np.nan, take.boxes)
    out = take.copy(
        boxes=boxes,
        valid=take.valid & ~bad,
        relations=take.relations if cfg.keep_file_relations else None,
    )
    per = ", ".join(f"{take.instances[i]} x{c}" for i, c in enumerate(bad.sum(0)) if c)
    out.history.append(
        f"outliers: {n} frames more than {cfg.max_jump_m} m from the "
        f"{window}-frame median ({per}); file relations "
        f"{'kept' if cfg.keep_file_relations else 'dropped (recomputed)'}"
    )
    return out
