"""Leave-one-subject-out cross-validation over subjects and seeds (paper section V).

Every (model, held-out subject, seed) is one run folder ``OUT/<model>/<subject>/seed<k>``;
finished runs are skipped on a rerun and unfinished ones resume from their last epoch. Training
uses the other subjects' takes with their augmented copies and the fold's normalisation
statistics; testing uses the held-out subject's recordings only. Every fold also scores the
trivial floors (:mod:`.floors`) on the same test windows: rows ``floor:<kind>`` of the tables,
with seed -1 (they do not depend on a seed). ``tasks`` restricts both sides
to those tasks (single-task); by default every task in the shards is used (multi-task; shards
built from several datasets give the mixed setting).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import resolve_task
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.training.floors import floor_metrics
from taskgraph_models.training.report import FLOOR_PREFIX, write_results
from taskgraph_models.training.trainer import TrainConfig, finished, train_run


def fold_takes(
    store: GraphStore, subject: str, tasks: Sequence[str] | None
) -> tuple[np.ndarray, np.ndarray]:
    train, test = loso_takes(store, subject)
    if tasks:
        full = {resolve_task(t) for t in tasks}
        ok = np.array([t["task"] in full for t in store.meta.takes])
        train, test = train[ok[train]], test[ok[test]]
    return train, test


def floor_rows(
    store: GraphStore, tasks: Sequence[str] | None = None, subjects: Sequence[str] | None = None
) -> list[dict]:
    """One row per (floor, held-out subject): the floors fitted on the fold's training takes
    and scored on its test takes (seed -1: they have none)."""
    rows = []
    for subject in subjects or store.meta.split["subjects"]:
        train, test = fold_takes(store, subject, tasks)
        if not len(train) or not len(test):
            continue
        norm = store.meta.normalisation["folds"][subject]
        floors = floor_metrics(GraphWindows(store, train, norm), GraphWindows(store, test, norm))
        rows += [{"model": f"{FLOOR_PREFIX}{kind}", "subject": subject, "seed": -1, **m}
                 for kind, m in floors.items()]  # fmt: skip
    return rows


def n_runs(
    store: GraphStore,
    models: Sequence[str],
    seeds: int,
    tasks: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
) -> int:
    """How many training runs :func:`cross_validate` has to do or skip."""
    folds = [s for s in subjects or store.meta.split["subjects"]
             if all(len(x) for x in fold_takes(store, s, tasks))]  # fmt: skip
    return len(models) * len(folds) * seeds


def cross_validate(
    store: GraphStore,
    models: Sequence[str],
    out: Path,
    seeds: Sequence[int] = (0, 1, 2, 3),
    cfg: TrainConfig = TrainConfig(),
    tasks: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
    model_overrides: dict | None = None,
    on_run: Callable[[str, str, int, str], None] | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
) -> pd.DataFrame:
    """Run (or resume) every fold and seed of every model; write the tables and the plot."""
    out = Path(out)
    subjects = list(subjects or store.meta.split["subjects"])
    if len(subjects) < 2 and subjects == list(store.meta.split["subjects"]):
        raise ValueError(
            f"leave-one-subject-out needs at least two subjects; the shards have {subjects}"
        )
    rows = floor_rows(store, tasks, subjects)
    for model in models:
        for subject in subjects:
            train, test = fold_takes(store, subject, tasks)
            if not len(train) or not len(test):
                continue
            norm = store.meta.normalisation["folds"][subject]
            for seed in seeds:
                run_dir = out / model / subject.replace("/", "_") / f"seed{seed}"
                done = finished(run_dir)
                if on_run:
                    on_run(model, subject, seed, "skipped" if done else "training")
                if done is None:
                    res = train_run(
                        store,
                        train,
                        test,
                        model,
                        run_dir,
                        replace(cfg, seed=seed),
                        norm,
                        model_overrides,
                        on_step=on_step,
                    )
                    metrics = res.metrics
                else:
                    metrics = done["test"]
                if on_run:
                    on_run(model, subject, seed, "done")
                rows.append({"model": model, "subject": subject, "seed": seed, **metrics})
    df = pd.DataFrame(rows)
    if len(df):
        title = (
            f"LOSO CV ({', '.join(tasks) if tasks else 'all tasks'}; {len(subjects)} "
            f"subjects x {len(seeds)} seeds)"
        )
        write_results(df, out, title)
    return df
