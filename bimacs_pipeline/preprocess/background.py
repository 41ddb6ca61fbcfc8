"""Background removal: drop the detections that are not part of the demonstration.

An instance (never a hand) is dropped, first matching reason wins:

1. ``never detected``: no valid frame at all;
2. ``outside workspace``: its median box centre lies outside ``[workspace_min, workspace_max]``;
3. ``low certainty``: its median certainty is below ``min_certainty``;
4. ``never near a hand, never moved``: it is not *involved*. Involved means any of

   - it is named as an action target in the take's labels (``keep_targets``): the ground truth
     says it was manipulated;
   - a hand's centre came within ``near_hand_m`` of the object's box for at least
     ``near_hand_min_s`` seconds in total (``near_from="box"``: the hand's box instead of its
     centre);
   - its centre moved: the norm of the per-axis ``still_quantile`` .. ``1 - still_quantile``
     percentile range of its centre exceeds ``still_m`` (a quantile range, not the path
     length: segmentation jitter adds path without displacement, and single-frame glitches of
     a metre would make the full range meaningless).

Dropping a node removes its entries from every per-node array and its row and column from
``relations``; ``target`` indices are remapped, and targets that pointed at a dropped node
become -1 (counted in the note). ``object_`` (the target's class) is left as labelled.
Which instances were dropped and why: the history note, or :func:`background_report`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.vocab import HANDS, OBJECT_ID

_HAND_IDS = np.array([OBJECT_ID[h] for h in HANDS])
NOT_INVOLVED = "never near a hand, never moved"


@dataclass(frozen=True)
class BackgroundConfig:
    """Thresholds of :func:`background` (canonical metres and seconds); see docs/preprocessing.md.

    The defaults were checked on all 28 real takes and on the synthetic release.
    """

    #: 0: the hand's centre must enter the object's box. Box-to-box distance is not usable on
    #: the ZED takes: the segmentation boxes of a hand grasping the bottle overlap the cereals
    #: box beside it for up to 3 s, while the hand's centre never enters it.
    near_hand_m: float = 0.0
    near_from: Literal["centre", "box"] = "centre"
    #: 0.1 s (3 frames at 30 fps): a tracking glitch of a frame or two is not an interaction.
    near_hand_min_s: float = 0.1
    #: 0.10 m: ZED box jitter of static clutter reaches 0.05 m (cereals_1), carried objects
    #: move 0.2 m or more.
    still_m: float = 0.10
    still_quantile: float = 0.025
    #: Canonical metres. Every real and synthetic centre (ZED depth spikes included) lies in
    #: x [-0.4, 0.8], y [-0.8, 0.42], z [-2.03, -0.48]: a wide margin; only far background goes.
    workspace_min: tuple[float, float, float] = (-1.5, -1.5, -3.0)
    workspace_max: tuple[float, float, float] = (1.5, 1.5, 0.5)
    #: 0.5: a detector's usual acceptance level; every real and synthetic track's median is >= 0.95.
    min_certainty: float = 0.5
    #: labelled targets always count as involved (rule 4 only; rules 1-3 still apply).
    keep_targets: bool = True


def _hand_mask(take: TakeArrays) -> np.ndarray:
    return np.isin(take.object_ids, _HAND_IDS)


def drop_reasons(take: TakeArrays, cfg: BackgroundConfig = BackgroundConfig()) -> dict[str, str]:
    """Instance name -> reason, for every instance :func:`background` would drop."""
    N = take.n_nodes
    hands = _hand_mask(take)
    ok = take.valid & np.isfinite(take.boxes).all(axis=-1)  # (T, N)
    centres = np.where(ok[..., None], take.centres(), np.nan)  # (T, N, 3)
    with warnings.catch_warnings():  # all-NaN columns of never-detected instances
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(centres, axis=0)  # (N, 3)
        cert = np.nanmedian(np.where(ok, take.certainty, np.nan), axis=0)  # (N,)
        q = 100.0 * np.array([cfg.still_quantile, 1.0 - cfg.still_quantile])
        lo_hi = np.nanpercentile(centres, q, axis=0)  # (2, N, 3)
    moved = np.linalg.norm(lo_hi[1] - lo_hi[0], axis=-1) > cfg.still_m

    hand_idx = np.flatnonzero(hands)
    lo, hi = take.boxes[..., 0::2], take.boxes[..., 1::2]  # (T, N, 3)
    if cfg.near_from == "centre":
        h_lo = h_hi = take.centres()[:, hand_idx]  # (T, H, 3)
    elif cfg.near_from == "box":
        h_lo, h_hi = lo[:, hand_idx], hi[:, hand_idx]
    else:
        raise ValueError(f"near_from must be 'centre' or 'box', got {cfg.near_from!r}")
    gap = np.maximum(lo[:, :, None] - h_hi[:, None], h_lo[:, None] - hi[:, :, None])  # (T,N,H,3)
    pair_ok = ok[:, :, None] & ok[:, None, hand_idx]
    dist = np.linalg.norm(np.maximum(np.where(pair_ok[..., None], gap, np.inf), 0.0), axis=-1)
    near_frames = (dist <= cfg.near_hand_m).any(axis=2).sum(axis=0)  # (N,)
    near = near_frames >= max(1, round(cfg.near_hand_min_s * take.fps))
    targeted = np.zeros(N, dtype=bool)
    if cfg.keep_targets:
        targeted[take.target[take.target >= 0]] = True
    involved = targeted | near | moved | (len(hand_idx) == 0)  # no hands: rule 4 not applicable

    wmin, wmax = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
    rules = (
        (~ok.any(axis=0), "never detected"),
        (~((median >= wmin) & (median <= wmax)).all(axis=-1), "outside workspace"),
        (cert < cfg.min_certainty, "low certainty"),
        (~involved, NOT_INVOLVED),
    )
    out: dict[str, str] = {}
    for hit, reason in rules:
        for i in np.flatnonzero(hit & ~hands):
            out.setdefault(take.instances[i], reason)
    return {name: out[name] for name in take.instances if name in out}  # node order


def drop_nodes(take: TakeArrays, names: set[str]) -> tuple[TakeArrays, int]:
    """``take`` without the named instances, and how many target labels were cleared."""
    keep = np.array([name not in names for name in take.instances], dtype=bool)
    new_index = np.full(take.n_nodes + 1, -1, dtype=np.int64)  # slot -1 maps -1 to -1
    new_index[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    target = new_index[take.target]
    cleared = int(((take.target >= 0) & (target < 0)).sum())
    relations = None if take.relations is None else take.relations[:, keep][:, :, keep]
    out = take.copy(
        instances=[n for n, k in zip(take.instances, keep) if k],
        object_ids=take.object_ids[keep].copy(),
        boxes=take.boxes[:, keep].copy(),
        valid=take.valid[:, keep].copy(),
        certainty=take.certainty[:, keep].copy(),
        target=target,
        relations=relations,
    )
    return out, cleared


def background(take: TakeArrays, cfg: BackgroundConfig = BackgroundConfig()) -> TakeArrays:
    """Drop the instances :func:`drop_reasons` names; the note lists each with its reason."""
    reasons = drop_reasons(take, cfg)
    out, cleared = drop_nodes(take, set(reasons))
    if reasons:
        listed = ", ".join(f"{name} ({why})" for name, why in reasons.items())
        note = f"background: dropped {listed}; {cleared} target labels cleared"
    else:
        note = f"background: kept all {take.n_nodes} instances"
    out.history.append(note)
    return out


def background_report(
    before: TakeArrays, after: TakeArrays, cfg: BackgroundConfig = BackgroundConfig()
) -> dict:
    """What :func:`background` did to ``before`` giving ``after`` (``cfg``: the config it used,
    to name the reasons): ``{"dropped": {name: reason}, "kept": [names],
    "targets_cleared": int}``. JSON-serialisable."""
    kept = set(after.instances)
    dropped = [n for n in before.instances if n not in kept]
    reasons = drop_reasons(before, cfg)
    old = np.asarray([n in kept for n in before.instances])
    targets = before.target[before.target >= 0]
    return {
        "dropped": {n: reasons.get(n, "unknown") for n in dropped},
        "kept": list(after.instances),
        "targets_cleared": int((~old[targets]).sum()),
    }
