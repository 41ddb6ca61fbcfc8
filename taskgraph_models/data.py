"""The model inputs: H-frame graph windows and their P-step targets, sliced from a shard store
(the keys are declared in :mod:`taskgraph_models.batch`).

A sample is a (take, frame t) pair. Its window is gathered by index from the per-frame arrays
of :class:`bimacs_pipeline.graphs.store.GraphStore` (nothing is materialised per sample), for a
whole batch at once with numpy fancy indexing:

* history frames ``t - (H-1)S, ..., t - S, t``; frames before the take's start are clamped to
  frame 0 and flagged in ``hist_mask``;
* prediction steps ``t + s, ..., t + Ps`` with ``s`` the window's stride (default S);
  steps past the take's end are masked (``horizon_mask``);
* per hand the ``n_past`` most recent action segments up to and including the current one.

Coordinates are standardised with the fold's :class:`~bimacs_pipeline.preprocess.Standardiser`
(``shards.json["normalisation"]``); ``GraphWindows.standardiser.inverse`` undoes it (metres).
Object targets use class ``n_objects`` for "no object" (idle); -1 marks unlabelled (ignored).
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor

from bimacs_pipeline.errors import InputError, UnknownNameError
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.preprocess.standardise import Moments, Standardiser
from taskgraph_models.batch import IGNORE, history_steps, object_class

#: the fold key of the later-takes protocol, ``later:N``: every person's last N recordings of
#: each task are the test, their earlier recordings (and those's augmented copies) the training
#: takes (:func:`later_takes`). Everywhere a held-out subject is named, this key may stand.
LATER_PREFIX = "later:"


def later_fold(n_later: int) -> str:
    """The fold key ``later:N`` of :func:`later_takes`."""
    return f"{LATER_PREFIX}{n_later}"


def later_count(fold: str | None) -> int | None:
    """N of a ``later:N`` fold key; None for a subject key (or None)."""
    if fold is None or not fold.startswith(LATER_PREFIX):
        return None
    text = fold[len(LATER_PREFIX) :]
    if not text.isdigit() or int(text) < 1:
        raise InputError(f"fold {fold!r}: later:N takes a count N of at least 1")
    return int(text)


def recording_order(take_id: str) -> tuple:
    """A sort key that orders recordings as they were taken: the numbers in the id compare as
    numbers (``take_2`` before ``take_10``)."""
    parts = re.split(r"(\d+)", take_id)  # text at even positions, digits at odd ones
    return tuple(int(x) if i % 2 else x for i, x in enumerate(parts))


def later_takes(store: GraphStore, n_later: int) -> tuple[np.ndarray, np.ndarray]:
    """Within each person: (train take indices, test take indices). Per (subject, task) the
    last ``n_later`` recordings in :func:`recording_order` are the test (unaugmented only); the
    earlier ones and their augmented copies train. Refuses a (subject, task) with no more than
    ``n_later`` recordings (nothing of it would be fitted on)."""
    takes = store.meta.takes
    sources: dict[tuple[str, str], set[str]] = {}
    for t in takes:
        sources.setdefault((t["subject_key"], t["task"]), set()).add(t["source_take"])
    later: set[str] = set()
    for (subject, task), ids in sorted(sources.items()):
        if len(ids) <= n_later:
            raise InputError(f"{later_fold(n_later)}: {subject} has {len(ids)} recording(s) of "
                             f"{task}; the split needs more than {n_later}")  # fmt: skip
        later |= set(sorted(ids, key=recording_order)[-n_later:])
    source = np.array([t["source_take"] for t in takes])
    aug = np.array([bool(t["augmentation"]) for t in takes])
    test = np.isin(source, sorted(later))
    return np.flatnonzero(~test), np.flatnonzero(test & ~aug)


def fold_split(store: GraphStore, fold: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) take indices of a fold key: a held-out subject (:func:`loso_takes`), a
    ``later:N`` key (:func:`later_takes`), or None (every take trains)."""
    n_later = later_count(fold)
    return loso_takes(store, fold) if n_later is None else later_takes(store, n_later)


def fit_normalisation(store: GraphStore, takes: np.ndarray) -> dict:
    """The standardisation fitted on every valid node centre of ``takes``' frames (what
    ``build-graphs`` stores per LOSO fold, computed from the store)."""
    frames = np.isin(store.take_of_frame, takes)  # (F,)
    centres = store.pos[frames][store.valid[frames]]  # (M, 3) metres
    return Standardiser.pooled([Moments.of(centres)]).to_dict()


def fold_normalisation(store: GraphStore, fold: str | None, train: np.ndarray) -> dict:
    """A fold's standardisation: a held-out subject's as ``shards.json`` stores it (fitted on
    the other subjects), a ``later:N`` fold's fitted on its ``train`` takes
    (:func:`fit_normalisation`), every take's for None."""
    if fold is None:
        return store.meta.normalisation["all"]
    if later_count(fold) is None:
        return store.meta.normalisation["folds"][fold]
    return fit_normalisation(store, train)


def loso_takes(store: GraphStore, test_subject: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-subject-out: (train take indices incl. augmented copies, test take indices of
    the held-out subject's recordings only). ``None``: every take trains, none tests."""
    keys = np.array([t["subject_key"] for t in store.meta.takes])
    aug = np.array([bool(t["augmentation"]) for t in store.meta.takes])
    if test_subject is None:
        return np.arange(store.n_takes), np.zeros(0, dtype=np.int64)
    if test_subject not in set(keys):
        known = ", ".join(sorted(map(str, set(keys))))
        raise UnknownNameError(f"unknown subject {test_subject!r}; the shards have {known}")
    return np.flatnonzero(keys != test_subject), np.flatnonzero((keys == test_subject) & ~aug)


def validation_takes(
    store: GraphStore,
    train_takes: np.ndarray,
    mode: str = "auto",
    rotate: int | None = None,
    test_takes: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, str]:
    """Split a fold's training takes into (fit takes, validation recordings, description).

    The validation split measures what the test measures, generalisation to a new person:

    * ``subject`` (nested LOSO): one training subject is held out, with its augmented copies
      removed from the fit takes; needs two subjects left to fit on. It is the last (sorted
      keys) of the dataset with the most training subjects, so that every dataset keeps a person
      to fit on where it can (a mixed ZED + OptiTrack fold holding out a ZED subject validates on
      an OptiTrack one and still fits on the other ZED subject). With ``rotate`` = k it is
      the (k mod n)-th of that dataset's n subjects instead (sorted keys), so that runs with
      different k (seeds) validate on, and so do not fit on, different people;
    * ``take``: per training subject its last recording (sorted ids) is held out, with that
      recording's augmented copies removed from the fit takes;
    * ``auto``: ``subject`` where at least two subjects would remain, else ``take`` where every
      subject has two recordings or more, else ``none``; where the ``test_takes`` are of
      people among the training subjects (a later-takes fold: :func:`later_takes`), ``take``
      where every subject has two recordings or more, else ``none``, since the test then
      measures the same people's later recordings;
    * ``none``: no validation (the final epoch is the result).

    Validation takes are unaugmented recordings only.
    """
    if mode not in ("auto", "subject", "take", "none"):
        raise ValueError(f"validation split {mode!r}: use auto, subject, take or none")
    takes = store.meta.takes
    train_takes = np.asarray(train_takes)
    if mode == "none" or not len(train_takes):
        return train_takes, np.zeros(0, np.int64), "no validation split"
    keys = np.array([takes[k]["subject_key"] for k in train_takes])
    source = np.array([takes[k]["source_take"] for k in train_takes])
    aug = np.array([bool(takes[k]["augmentation"]) for k in train_takes])
    subjects = sorted(set(keys))
    if mode == "auto":
        per_subject = [len(set(source[(keys == s) & ~aug])) for s in subjects]
        tested = {takes[k]["subject_key"] for k in (test_takes if test_takes is not None else [])}
        by_person = len(subjects) >= 3 and not (tested and tested <= set(subjects))
        mode = "subject" if by_person else "take" if min(per_subject) >= 2 else "none"
        if mode == "none":
            return train_takes, np.zeros(0, np.int64), "no validation split (one take a subject)"
    if mode == "subject":
        if len(subjects) < 3:
            raise InputError(f"validation split 'subject' (nested LOSO) needs three training "
                             f"subjects; the fold has {', '.join(map(str, subjects))}")
        by_dataset: dict[str, list[str]] = {}
        for s in subjects:
            by_dataset.setdefault(s.split("/")[0], []).append(s)
        largest = max(sorted(by_dataset), key=lambda d: len(by_dataset[d]))
        pool = by_dataset[largest]
        val_subject = pool[-1] if rotate is None else pool[rotate % len(pool)]
        held = keys == val_subject
        how = f"validation subject {val_subject}"
    else:
        last = {s: max(source[(keys == s) & ~aug]) for s in subjects if ((keys == s) & ~aug).any()}
        held = np.isin(source, list(last.values()))
        if held.all():
            raise InputError("validation split 'take': a validation take per subject leaves "
                             "nothing to fit on")
        how = f"validation takes {', '.join(sorted(last.values()))}"
    return train_takes[~held], train_takes[held & ~aug], how


class GraphWindows(torch.utils.data.Dataset):
    """Samples of the given takes. ``normalisation``: {"mean": [3], "std": [3]}."""

    def __init__(
        self,
        store: GraphStore,
        takes: np.ndarray,
        normalisation: dict,
        min_history: int = 0,
        labelled_only: bool = True,
    ) -> None:
        self.store = store
        self.spec = store.meta.window  # the shards' WindowSpec
        self.n_objects = len(store.meta.vocabulary["objects"])
        self.standardiser = Standardiser.from_dict(normalisation)
        self.std = np.asarray(self.standardiser.std, np.float32)  # (3,) metres per unit
        self.pos = np.where(
            store.valid[..., None], self.standardiser.transform(store.pos.astype(np.float32)), 0.0
        ).astype(np.float32)  # (F, N, 3) standardised once
        take_of = store.take_of_frame
        local = np.arange(len(take_of)) - store.take_offset[take_of]
        keep = np.isin(take_of, takes) & (local >= min_history)
        if labelled_only:
            keep &= (store.action >= 0).any(axis=1)
        self.frames = np.flatnonzero(keep)  # (M,) global frame of each sample
        n_left = np.bincount(
            np.repeat(np.arange(store.n_takes), np.diff(store.seg_offset)),
            weights=(store.seg_hand == 0),
            minlength=store.n_takes,
        ).astype(int)
        self.seg_first = np.stack([store.seg_offset[:-1], store.seg_offset[:-1] + n_left], 1)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {k: v[0] for k, v in self.batch(np.array([i])).items()}

    def __getitems__(self, idx: list[int]) -> dict[str, Tensor]:
        return self.batch(np.asarray(idx))

    def batch(self, idx: np.ndarray) -> dict[str, Tensor]:
        """Samples ``idx`` (B,) -> the model's input and target tensors (see module docstring)."""
        st, sp = self.store, self.spec
        g = self.frames[idx]  # (B,) global frame
        k = st.take_of_frame[g]  # (B,) take
        off = st.take_offset[k]  # (B,)
        t = g - off  # (B,) frame within the take
        T = st.take_offset[k + 1] - off  # (B,)
        th, hist_mask = history_steps(t, sp.H, sp.S)  # (B, H) clamped frames, in-take mask
        gh = off[:, None] + th  # (B, H)
        tf = t[:, None] + sp.stride * np.arange(1, sp.P + 1)  # (B, P)
        horizon_mask = tf < T[:, None]
        gf = off[:, None] + np.minimum(tf, T[:, None] - 1)  # (B, P)
        gn = off + np.minimum(t + sp.stride, T - 1)  # (B,) the next step

        pos_h = self.pos[gh].transpose(0, 2, 1, 3)  # (B, H, N, 3) -> (B, N, H, 3)
        valid_h = (st.valid[gh] & hist_mask[..., None]).transpose(0, 2, 1)  # (B, N, H)
        edges_h = (
            st.edges[gh].transpose(0, 2, 3, 1).astype(np.int32)
        )  # (B, H, N, N) -> (B, N, N, H)
        motion = self.pos[gf].transpose(0, 2, 1, 3)  # (B, P, N, 3) -> (B, N, P, 3)
        motion_mask = (st.valid[gf] & horizon_mask[..., None]).transpose(0, 2, 1)  # (B, N, P)

        n = self.n_objects  # object classes: ids, n = "no object"
        act_f = np.where(horizon_mask[..., None], st.action[gf], IGNORE)  # (B, P, 2)
        obj_f = object_class(st.object_[gf], act_f, n)
        seg = st.segment[g]  # (B, 2) global segment of the current frame
        hidx = seg[:, :, None] - np.arange(sp.n_past)[::-1]  # (B, 2, n_past), oldest first
        past_mask = hidx >= self.seg_first[k][:, :, None]
        hidx = np.maximum(hidx, 0)
        past_act = np.where(past_mask, st.seg_action[hidx], IGNORE)
        node_obj = st.object_ids[k]  # (B, N)
        out = {
            "node_object": node_obj, "node_mask": node_obj >= 0, "task": st.task_id[k],
            "pos": pos_h, "pos_valid": valid_h, "edges": edges_h,
            "hist_frames": th, "hist_mask": hist_mask, "t": t,
            "action": st.action[g], "object": object_class(st.object_[g], st.action[g], n),
            "next_action": st.action[gn],
            "next_object": object_class(st.object_[gn], st.action[gn], n),
            "future_action": np.where(st.action[g] >= 0, st.future_action[g], IGNORE),
            "future_object": object_class(st.future_object[g], st.action[g], n),
            "horizon_action": act_f.transpose(0, 2, 1),  # (B, 2, P)
            "horizon_object": obj_f.transpose(0, 2, 1),
            "horizon_mask": horizon_mask, "motion": motion, "motion_mask": motion_mask,
            "past_action": past_act,
            "past_object": object_class(np.where(past_mask, st.seg_object[hidx], -1), past_act, n),
            "past_start": np.where(past_mask, st.seg_start[hidx], 0),
            "past_mask": past_mask,
        }  # fmt: skip
        return {k_: torch.from_numpy(np.ascontiguousarray(v)) for k_, v in out.items()}

    def iter_batches(
        self, batch_size: int, shuffle: bool = True, generator: np.random.Generator | None = None
    ) -> Iterator[dict[str, Tensor]]:
        """Batches over the whole dataset (a permutation when ``shuffle``)."""
        order = (
            (generator or np.random.default_rng()).permutation(len(self))
            if shuffle
            else np.arange(len(self))
        )
        for a in range(0, len(order), batch_size):
            yield self.batch(order[a : a + batch_size])
