"""Score trained bundles, alone and as a seed ensemble, on one held-out subject.

``taskgraph evaluate`` calls :func:`score_bundles`: each bundle's test metrics, the
ensemble's (:mod:`taskgraph_models.ensemble`) where there are several, and the fold's trivial
floors, all through the same :class:`~.metrics.MetricAccumulator` on the same windows, as one
table of rows like those of ``taskgraph cv``, and the same per test take
(:func:`~.metrics.evaluate_per_take`). A bundle that saw any of the test takes in its
fit or validation split is refused: its score would not be a new person's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from bimacs_pipeline.errors import InputError
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.bundle import Bundle, BundleError
from taskgraph_models.data import GraphWindows, fold_split
from taskgraph_models.device import resolve_device
from taskgraph_models.ensemble import load_ensemble
from taskgraph_models.training.floors import FLOORS, Floor
from taskgraph_models.training.metrics import evaluate_with_takes, take_rows
from taskgraph_models.training.motion_report import motion_report
from taskgraph_models.training.report import FLOOR_PREFIX
from taskgraph_models.training.switches import switch_report

#: the model name of the ensemble's row: ``<member model>:ensemble`` (``mixed:ensemble`` when
#: the members are different models)
ENSEMBLE_SUFFIX = ":ensemble"


def check_unseen(store: GraphStore, paths: Sequence[Path], bundles: Sequence[Bundle],
                 test: np.ndarray, subject: str) -> None:  # fmt: skip
    """Refuse a bundle whose fit or validation takes include any of the ``test`` takes."""
    test_ids = {store.meta.takes[k]["take_id"] for k in test}
    for p, b in zip(paths, bundles, strict=True):
        shards = b.provenance.get("shards", {})
        seen = test_ids & set(shards.get("take_ids", []) + shards.get("validation_take_ids", []))
        if seen:
            raise BundleError(f"{p}: trained or validated on {len(seen)} of the {len(test_ids)} "
                              f"test takes of {subject} (e.g. {sorted(seen)[0]}); evaluate it on "
                              "the subject it held out")  # fmt: skip


def ensemble_name(bundles: Sequence[Bundle]) -> str:
    names = {b.name for b in bundles}
    return (names.pop() if len(names) == 1 else "mixed") + ENSEMBLE_SUFFIX


def ensemble_scores(store: GraphStore, paths: Sequence[Path], test: np.ndarray, subject: str,
                    batch_size: int = 256, device: str = "cpu"
                    ) -> tuple[dict[str, float], list[dict]]:  # fmt: skip
    """The metrics of the seed ensemble of the bundles at ``paths`` on the ``test`` takes of
    ``subject`` (refused where a bundle saw one of them: :func:`check_unseen`), pooled and per
    take (:func:`~.metrics.take_rows`), from one pass."""
    vocab, window = Vocabulary.from_dict(store.meta.vocabulary), store.meta.window
    ensemble, bundles = load_ensemble(paths, vocab, window)
    check_unseen(store, paths, bundles, test, subject)
    test_ds = GraphWindows(store, test, bundles[0].standardiser.to_dict())
    dev = resolve_device(device)
    pooled, per_take = evaluate_with_takes(ensemble.to(dev), test_ds, batch_size, dev)
    return pooled, take_rows(test_ds, per_take)


def ensemble_metrics(store: GraphStore, paths: Sequence[Path], test: np.ndarray, subject: str,
                     batch_size: int = 256, device: str = "cpu") -> dict[str, float]:  # fmt: skip
    """The pooled metrics of :func:`ensemble_scores`."""
    return ensemble_scores(store, paths, test, subject, batch_size, device)[0]


def _contenders(
    store: GraphStore, paths: Sequence[Path], subject: str
) -> tuple[list[tuple[dict, torch.nn.Module]], GraphWindows]:
    """What :func:`score_bundles` scores, as (row identity, model) pairs: every bundle, their
    ensemble when there are two or more (seed -1), the floors fitted on the fold's training
    takes; and the test windows."""
    vocab, window = Vocabulary.from_dict(store.meta.vocabulary), store.meta.window
    ensemble, bundles = load_ensemble(paths, vocab, window)
    train, test = fold_split(store, subject)
    if not len(test):
        raise InputError(f"{subject}: the shards hold no test takes of this subject")
    check_unseen(store, paths, bundles, test, subject)
    norm = bundles[0].standardiser.to_dict()
    test_ds = GraphWindows(store, test, norm)
    out: list[tuple[dict, torch.nn.Module]] = []
    for p, b in zip(paths, bundles, strict=True):
        seed = b.provenance.get("train", {}).get("config", {}).get("seed", -1)
        out.append(({"model": b.name, "subject": subject, "seed": seed, "bundle": str(p)},
                    b.model))  # fmt: skip
    if len(bundles) > 1:
        out.append(({"model": ensemble_name(bundles), "subject": subject, "seed": -1,
                     "bundle": ";".join(map(str, paths))}, ensemble))  # fmt: skip
    train_ds = GraphWindows(store, train, norm)
    out += [({"model": f"{FLOOR_PREFIX}{k}", "subject": subject, "seed": -1, "bundle": ""},
             Floor.for_fold(k, train_ds)) for k in FLOORS]  # fmt: skip
    return out, test_ds


class BundleScores(NamedTuple):
    """What :func:`score_bundles` gives: the metric rows, the optional reports' rows and the
    metrics of every contender on each test take."""

    rows: list[dict]
    switches: list[dict]  # one per (model, next-step metric); empty unless asked for
    motion: list[dict]  # one per (model, node group, prediction step); empty unless asked for
    per_take: list[dict]  # one per (model, test take): take id, its windows, the metrics


def score_bundles(
    store: GraphStore,
    paths: Sequence[Path],
    subject: str,
    batch_size: int = 256,
    device: str = "cpu",
    switches: bool = False,
    motion: bool = False,
) -> BundleScores:
    """Rows (model, subject, seed, bundle, the metrics) of every bundle, their ensemble when
    there are two or more (seed -1) and the floors fitted on the fold's training takes; with
    ``switches`` the :func:`~.switches.switch_report` of each of them, one row per (model,
    next-step metric), and with ``motion`` the :func:`~.motion_report.motion_report`, one row
    per (model, node group, prediction step). ``per_take`` holds one row per (contender, test
    take): the row's identity, ``take`` (its id), ``windows`` and the metrics on that take, from
    the same pass as the pooled row. The bundles are loaded and the windows built once for all
    of them."""
    contenders, test_ds = _contenders(store, paths, subject)
    dev = resolve_device(device)
    scores = BundleScores([], [], [], [])
    for row, m in contenders:
        m = m.to(dev)
        pooled, per_take = evaluate_with_takes(m, test_ds, batch_size, dev)
        scores.rows.append({**row, **pooled})
        scores.per_take.extend({**row, **r} for r in take_rows(test_ds, per_take))
        if switches:
            for metric, rep in switch_report(m, test_ds, batch_size, dev).items():
                scores.switches.append({**row, "metric": metric, **rep})
        if motion:
            scores.motion.extend({**row, **rep}
                                 for rep in motion_report(m, test_ds, batch_size, dev))  # fmt: skip
    return scores


def evaluate_bundles(
    store: GraphStore,
    paths: Sequence[Path],
    subject: str,
    batch_size: int = 256,
    device: str = "cpu",
) -> list[dict]:
    """The metric rows of :func:`score_bundles`."""
    return score_bundles(store, paths, subject, batch_size, device).rows
