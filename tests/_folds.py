"""One leave-one-subject-out fold of a store, as the prior tests use it."""

from __future__ import annotations

import numpy as np

from taskgraph_models.data import GraphWindows, loso_takes


def fold(
    store, subject: str = "zed/subject_3"
) -> tuple[np.ndarray, np.ndarray, dict, GraphWindows, GraphWindows]:
    """(train takes, test takes, the fold's normalisation, train windows, test windows)."""
    tr, te = loso_takes(store, subject)
    norm = store.meta.normalisation["folds"][subject]
    return tr, te, norm, GraphWindows(store, tr, norm), GraphWindows(store, te, norm)
