"""Leave-one-subject-out cross-validation over subjects and seeds (paper section V).

Every (model, held-out subject, seed) is one run folder ``OUT/<model>/<subject>/seed<k>``;
finished runs are skipped on a rerun and unfinished ones resume from their last epoch. Training
uses the other subjects' takes with their augmented copies and the fold's normalisation
statistics; testing uses the held-out subject's recordings only. Every fold also scores the
trivial floors (:mod:`.floors`) on the same test windows: rows ``floor:<kind>`` of the tables,
with seed -1 (they do not depend on a seed). With ``ensemble`` every fold with two or more
finished seeds of a model also scores their seed ensemble (:mod:`taskgraph_models.ensemble`):
rows ``<model>:ensemble``, seed -1. ``tasks`` restricts both sides
to those tasks (single-task); by default every task in the shards is used (multi-task; shards
built from several datasets give the mixed setting).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import resolve_task
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.training.bundle_eval import ENSEMBLE_SUFFIX, ensemble_metrics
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


class CVRun(NamedTuple):
    """One training run of the grid: a model, a held-out subject and a seed."""

    model: str
    subject: str
    seed: int


def check_subjects(store: GraphStore, subjects: Sequence[str] | None) -> list[str]:
    """The held-out subjects (default: every subject of the shards); refuses shards with one."""
    subjects = list(subjects or store.meta.split["subjects"])
    if len(subjects) < 2 and subjects == list(store.meta.split["subjects"]):
        raise ValueError(
            f"leave-one-subject-out needs at least two subjects; the shards have {subjects}"
        )
    return subjects


def cv_runs(
    store: GraphStore,
    models: Sequence[str],
    seeds: Sequence[int],
    tasks: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
) -> list[CVRun]:
    """The grid models x held-out subjects x seeds, in that order, leaving out folds without
    training or test takes (job expansion, shared with :mod:`taskgraph_models.sweep`)."""
    folds = [s for s in subjects or store.meta.split["subjects"]
             if all(len(x) for x in fold_takes(store, s, tasks))]  # fmt: skip
    return [CVRun(m, s, k) for m in models for s in folds for k in seeds]


def run_dir(out: Path, run: CVRun) -> Path:
    """``OUT/<model>/<subject>/seed<k>`` (the subject's ``/`` becomes ``_``)."""
    return Path(out) / run.model / run.subject.replace("/", "_") / f"seed{run.seed}"


def run_cv_job(
    store: GraphStore,
    run: CVRun,
    folder: Path,
    cfg: TrainConfig = TrainConfig(),
    tasks: Sequence[str] | None = None,
    model_overrides: dict | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> dict[str, float]:
    """One run of the grid in ``folder`` with ``cfg`` at the run's seed: the test metrics of a
    finished run, else train (or resume from ``last/``) and return them."""
    done = finished(folder)
    if done is not None:
        return done["test"]
    train, test = fold_takes(store, run.subject, tasks)
    norm = store.meta.normalisation["folds"][run.subject]
    res = train_run(store, train, test, run.model, folder, replace(cfg, seed=run.seed), norm,
                    model_overrides, on_step=on_step, on_epoch=on_epoch)  # fmt: skip
    return res.metrics


def cv_title(tasks: Sequence[str] | None, n_subjects: int, n_seeds: int) -> str:
    return (
        f"LOSO CV ({', '.join(tasks) if tasks else 'all tasks'}; {n_subjects} "
        f"subjects x {n_seeds} seeds)"
    )


def ensemble_rows(
    store: GraphStore,
    runs: Sequence[CVRun],
    out: Path,
    tasks: Sequence[str] | None = None,
    device: str = "cpu",
) -> list[dict]:
    """One row per (model, held-out subject) with two or more finished ``runs``: the seed
    ensemble of their ``final/`` bundles on the fold's test takes (seed -1)."""
    groups: dict[tuple[str, str], list[CVRun]] = {}
    for r in runs:
        groups.setdefault((r.model, r.subject), []).append(r)
    rows = []
    for (model, subject), members in groups.items():
        if len(members) < 2:
            continue
        _, test = fold_takes(store, subject, tasks)
        paths = [run_dir(out, r) / "final" for r in sorted(members, key=lambda r: r.seed)]
        m = ensemble_metrics(store, paths, test, subject, device=device)
        rows.append({"model": model + ENSEMBLE_SUFFIX, "subject": subject, "seed": -1, **m})
    return rows


def aggregate(
    store: GraphStore,
    results: Sequence[tuple[CVRun, dict[str, float]]],
    out: Path,
    tasks: Sequence[str] | None,
    subjects: Sequence[str],
    n_seeds: int,
    missing: Sequence[str] = (),
    ensemble: bool = False,
    device: str = "cpu",
) -> pd.DataFrame:
    """The floors of every fold, then one row per finished run (and, with ``ensemble``, per
    fold's seed ensemble: :func:`ensemble_rows`); writes the tables and the plot (``missing``:
    runs without a result, listed in the summary)."""
    rows = floor_rows(store, tasks, subjects)
    rows += [{"model": r.model, "subject": r.subject, "seed": r.seed, **m} for r, m in results]
    if ensemble:
        rows += ensemble_rows(store, [r for r, _ in results], out, tasks, device)
    df = pd.DataFrame(rows)
    if len(df):
        write_results(df, Path(out), cv_title(tasks, len(subjects), n_seeds), missing)
    return df


def n_runs(
    store: GraphStore,
    models: Sequence[str],
    seeds: int,
    tasks: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
) -> int:
    """How many training runs :func:`cross_validate` has to do or skip."""
    return len(cv_runs(store, models, range(seeds), tasks, subjects))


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
    ensemble: bool = False,
) -> pd.DataFrame:
    """Run (or resume) every fold and seed of every model, one after another in this process;
    write the tables and the plot (``taskgraph sweep`` runs the same grid on an executor).
    ``ensemble``: add each fold's seed ensemble (:func:`ensemble_rows`)."""
    out = Path(out)
    subjects = check_subjects(store, subjects)
    results = []
    for run in cv_runs(store, models, seeds, tasks, subjects):
        folder = run_dir(out, run)
        if on_run:
            on_run(*run, "skipped" if finished(folder) is not None else "training")
        metrics = run_cv_job(store, run, folder, cfg, tasks, model_overrides, on_step)
        if on_run:
            on_run(*run, "done")
        results.append((run, metrics))
    return aggregate(store, results, out, tasks, subjects, len(seeds), ensemble=ensemble,
                     device=cfg.device)  # fmt: skip
