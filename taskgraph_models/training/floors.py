"""The trivial floors every learned result stands beside.

Each floor is a module with a model's output dict (the keys of ``models.base.OUTPUT_SHAPES``),
so it is scored by the same :class:`~taskgraph_models.training.metrics.MetricAccumulator` on
the same windows and masks as the models:

* ``repeat_hold``: *repeat current* for every label (a_t, o_t for a_{t+1}, a_F and every
  horizon step) and *hold position* for motion (every object stays where it is at t);
* ``successor_velocity``: *successor* for a_F and o_F (the most frequent next different
  segment after the current (action, object) pair in the fold's training takes, counted once
  per segment and hand; a pair never seen in training falls back to the most frequent successor
  of its action, then to repeating), *repeat current* for a_{t+1} and the horizon, and
  *constant velocity* for motion (the displacement over the last history step, S frames,
  extrapolated linearly to every prediction step; hold where the previous step is missing);
* ``timing_hold``: *successor on time*: each hand's current segment ends when the training
  takes' segment durations say it most probably has, and the successor pair follows. For
  prediction step k (frame t + k * stride) with the current segment e frames old, the chance
  that it has ended is p_k = P(D <= e + k * stride | D > e) over the training segments of the
  current action (durations D in frames, counted once per segment and hand; the last segment of
  a take counts with its cut length), and the successor is predicted where
  p_k * q > 1 - p_k, q the share of the current pair's transitions that go to its most frequent
  successor (the label more probable under those statistics). That rule gives a_{t+1}, o_{t+1}
  (step 1) and every horizon step; a_F, o_F are *successor*, motion *hold position*. A single
  switch per horizon (the successor's own end is not predicted).

A model that does not beat these on held-out subjects has not learnt the task.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from bimacs_pipeline.graphs.config import WindowSpec
from taskgraph_models.batch import object_class
from taskgraph_models.data import GraphWindows
from taskgraph_models.models.features import one_hot
from taskgraph_models.models.timing import elapsed_frames, ended_probability
from taskgraph_models.training.metrics import evaluate

FLOORS = ("repeat_hold", "successor_velocity", "timing_hold")


def transition_counts(ds: GraphWindows) -> np.ndarray:
    """(A, O + 1, A * (O + 1)) int64: how often each (a_F, o_F class) follows each (action,
    object class) pair in the dataset ``ds`` (the fold's training takes), counted once per
    segment and hand, real transitions only (not the end of a take, where a_F repeats)."""
    st, n_obj = ds.store, ds.n_objects
    A, O1 = len(st.meta.vocabulary["actions"]), n_obj + 1
    seg = np.unique(st.segment[ds.frames].ravel())  # (G',) every training segment once
    take = np.repeat(np.arange(st.n_takes), np.diff(st.seg_offset))[seg]
    first = st.take_offset[take] + st.seg_start[seg]  # (G',) global first frame
    hand = st.seg_hand[seg]
    a = st.action[first, hand]
    o = object_class(st.object_[first, hand], a, n_obj)
    fa = st.future_action[first, hand]
    fo = object_class(st.future_object[first, hand], a, n_obj)
    keep = (a >= 0) & (fa >= 0) & ((fa != a) | (fo != o))  # a real transition
    counts = np.zeros((A, O1, A * O1), np.int64)
    np.add.at(counts, (a[keep], o[keep], fa[keep] * O1 + fo[keep]), 1)
    return counts


def successor_table(ds: GraphWindows) -> np.ndarray:
    """The fold's successor map from the training dataset ``ds``: (A, O + 1, 2) int64, the most
    frequent (a_F, o_F class) after each (action, object class) pair; -1 where never seen."""
    counts = transition_counts(ds)
    O1 = counts.shape[1]
    by_action = counts.sum(1)  # (A, A * O1)
    best = np.where(counts.sum(-1) > 0, counts.argmax(-1), -1)  # (A, O1)
    fallback = np.where(by_action.sum(-1) > 0, by_action.argmax(-1), -1)  # (A,)
    best = np.where(best >= 0, best, fallback[:, None])
    return np.stack([np.where(best >= 0, best // O1, -1), np.where(best >= 0, best % O1, -1)], -1)


def successor_share(ds: GraphWindows) -> np.ndarray:
    """(A, O + 1) float64: the share of each pair's transitions in ``ds`` that go to the pair
    :func:`successor_table` predicts (its action's share where the pair was never seen, 0 where
    neither was): how often a switch predicted from that table is right."""
    counts = transition_counts(ds)
    by_action = counts.sum(1)  # (A, A * O1)
    pair = counts.max(-1) / np.maximum(counts.sum(-1), 1)  # (A, O1)
    action = by_action.max(-1) / np.maximum(by_action.sum(-1), 1)  # (A,)
    return np.where(counts.sum(-1) > 0, pair, action[:, None])


def duration_survival(ds: GraphWindows) -> np.ndarray:
    """(A, D_max + 2) int64: per action, how many of the training segments of ``ds`` (each
    once per hand, as in :func:`transition_counts`) last more than d frames, d = 0..D_max + 1
    (the last column is 0)."""
    st = ds.store
    A = len(st.meta.vocabulary["actions"])
    seg = np.unique(st.segment[ds.frames].ravel())  # (G',) every training segment once
    # each hand's column indexes that hand's segments: a segment's frames are its count
    length = np.bincount(st.segment.ravel(), minlength=len(st.seg_start))[seg]  # (G',) frames
    a = st.seg_action[seg]
    keep = a >= 0
    d_max = int(length.max()) if len(length) else 0
    # survival[a, d] = #(length > d): counts of each (action, length), summed from the top
    hist = np.zeros((A, d_max + 2), np.int64)
    np.add.at(hist, (a[keep], length[keep]), 1)
    return hist[:, ::-1].cumsum(1)[:, ::-1] - hist  # (A, D_max + 2)


def successor_log_prior(ds: GraphWindows, alpha: float = 0.5) -> np.ndarray:
    """(A, O + 1, A) float32: log p(a_F | a_t, o_t class) in the training dataset ``ds``, each
    count smoothed by ``alpha``; a pair never seen in training backs off to its action's
    successors, an action never seen to uniform (all equal: no preference). The starting
    point of the decoder's successor prior (``DecoderConfig.successor_prior``)."""
    counts = transition_counts(ds)
    A, O1 = counts.shape[0], counts.shape[1]
    c = counts.reshape(A, O1, A, O1).sum(-1).astype(np.float64)  # (A, O1, A) over o_F
    by_action = c.sum(1, keepdims=True)  # (A, 1, A)
    c = np.where(c.sum(-1, keepdims=True) > 0, c, by_action)  # back off where never seen
    p = (c + alpha) / (c.sum(-1, keepdims=True) + alpha * A)
    return np.log(p).astype(np.float32)


class Floor(nn.Module):
    """A trivial predictor with the models' interface (``floor(batch) -> outputs``)."""

    def __init__(self, kind: str, n_actions: int, n_objects: int, window: WindowSpec,
                 successors: np.ndarray | None = None, survival: np.ndarray | None = None,
                 share: np.ndarray | None = None) -> None:  # fmt: skip
        super().__init__()
        if kind not in FLOORS:
            raise ValueError(f"unknown floor {kind!r}; known: {', '.join(FLOORS)}")
        if kind != "repeat_hold" and successors is None:
            raise ValueError(f"the {kind} floor needs the training takes' successor table")
        if kind == "timing_hold" and (survival is None or share is None):
            raise ValueError("the timing floor needs the training takes' segment durations "
                             "and successor shares")  # fmt: skip
        self.kind, self.A, self.O1, self.P = kind, n_actions, n_objects + 1, window.P
        self.stride = window.stride  # frames per prediction step
        self.steps_per_history = window.stride / window.S  # prediction / history step, frames
        self.successors = None if successors is None else torch.as_tensor(successors)
        self.survival = None if survival is None else torch.as_tensor(survival)
        self.share = None if share is None else torch.as_tensor(share)

    @classmethod
    def for_fold(cls, kind: str, train: GraphWindows) -> Floor:
        succ = successor_table(train) if kind != "repeat_hold" else None
        timing = kind == "timing_hold"
        A = len(train.store.meta.vocabulary["actions"])
        return cls(kind, A, train.n_objects, train.spec, succ,
                   duration_survival(train) if timing else None,
                   successor_share(train) if timing else None)  # fmt: skip

    def _switched(self, batch: dict[str, Tensor], known: Tensor) -> Tensor:
        """(B, 2, P) bool: where the timing rule predicts the current segment has ended by
        prediction step k (module docstring)."""
        a, o = batch["action"].clamp_min(0), batch["object"].clamp_min(0)  # (B, 2)
        ahead = torch.arange(1, self.P + 1) * self.stride  # (P,) frames
        ended = ended_probability(self.survival, a, elapsed_frames(batch), ahead)  # (B, 2, P)
        q = self.share[a, o].to(ended.dtype)[..., None]  # (B, 2, 1)
        return known[..., None] & (ended * q > 1 - ended)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        a, o = batch["action"], batch["object"]  # (B, 2)
        P, A, O1 = self.P, self.A, self.O1
        fa, fo = a, o
        if self.successors is not None:
            known = a >= 0
            s = self.successors[a.clamp_min(0), o.clamp_min(0)]  # (B, 2, 2)
            ok = known & (s[..., 0] >= 0)
            fa, fo = torch.where(ok, s[..., 0], a), torch.where(ok, s[..., 1], o)
        ha, ho = a[..., None].expand(-1, -1, P), o[..., None].expand(-1, -1, P)  # (B, 2, P)
        if self.kind == "timing_hold":
            sw = self._switched(batch, known & ok)  # (B, 2, P)
            ha = torch.where(sw, fa[..., None], ha)
            ho = torch.where(sw, fo[..., None], ho)
        pos, valid = batch["pos"], batch["pos_valid"]  # (B, N, H, 3), (B, N, H)
        now = pos[:, :, -1]  # (B, N, 3)
        k = torch.arange(1, P + 1, dtype=now.dtype)[None, None, :, None]  # (1, 1, P, 1)
        motion = now[:, :, None].expand(-1, -1, P, -1)  # (B, N, P, 3) hold position
        if self.kind == "successor_velocity" and pos.shape[2] > 1:
            both = (valid[:, :, -1] & valid[:, :, -2])[..., None]  # (B, N, 1)
            v = torch.where(both, now - pos[:, :, -2], 0.0)  # (B, N, 3) per history step
            motion = motion + v[:, :, None] * k * self.steps_per_history
        return {
            "next_action": one_hot(ha[..., 0], A),
            "next_object": one_hot(ho[..., 0], O1),
            "future_action": one_hot(fa, A),
            "future_object": one_hot(fo, O1),
            "horizon_action": one_hot(ha, A),  # (B, 2, P, A)
            "horizon_object": one_hot(ho, O1),
            "motion": motion,
        }


def floor_metrics(train: GraphWindows, test: GraphWindows) -> dict[str, dict[str, float]]:
    """Every floor's metrics on ``test``, fitted (successor table) on ``train``."""
    return {kind: evaluate(Floor.for_fold(kind, train), test) for kind in FLOORS}
