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
built from several datasets give the mixed setting). Beside the pooled tables, ``per_take.csv``
and ``per_take.md`` hold every row's metrics on each test take of its fold (a person's pooled
score can hide a take under a floor; the summary names such takes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.errors import InputError
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import Vocabulary, resolve_task
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import (
    GraphWindows,
    fold_normalisation,
    fold_split,
    later_count,
)
from taskgraph_models.device import resolve_device
from taskgraph_models.training.bundle_eval import ENSEMBLE_SUFFIX, ensemble_scores
from taskgraph_models.training.floors import FLOORS, Floor
from taskgraph_models.training.identity import check_job, job_record
from taskgraph_models.training.metrics import evaluate_per_take, evaluate_with_takes, take_rows
from taskgraph_models.training.report import FLOOR_PREFIX, write_results
from taskgraph_models.training.trainer import TrainConfig, finished, train_run


def fold_takes(
    store: GraphStore, subject: str, tasks: Sequence[str] | None
) -> tuple[np.ndarray, np.ndarray]:
    train, test = fold_split(store, subject)
    if tasks:
        full = {resolve_task(t) for t in tasks}
        ok = np.array([t["task"] in full for t in store.meta.takes])
        train, test = train[ok[train]], test[ok[test]]
    return train, test


class Scored(NamedTuple):
    """Rows of the pooled tables and of the per-take table (``per_take.csv``)."""

    rows: list[dict]  # one per (model row, held-out subject)
    per_take: list[dict]  # one per (model row, test take): its id, windows and metrics


def floor_scores(
    store: GraphStore, tasks: Sequence[str] | None = None, subjects: Sequence[str] | None = None
) -> Scored:
    """Per held-out subject every floor, fitted once on the fold's training takes and scored on
    its test takes in one pass: one row per (floor, subject) and one per (floor, test take)
    (seed -1: they have none)."""
    out = Scored([], [])
    for subject in subjects or store.meta.split["subjects"]:
        train, test = fold_takes(store, subject, tasks)
        if not len(train) or not len(test):
            continue
        norm = fold_normalisation(store, subject, train)
        train_ds, test_ds = GraphWindows(store, train, norm), GraphWindows(store, test, norm)
        for kind in FLOORS:
            pooled, per_take = evaluate_with_takes(Floor.for_fold(kind, train_ds), test_ds)
            row = {"model": f"{FLOOR_PREFIX}{kind}", "subject": subject, "seed": -1}
            out.rows.append({**row, **pooled})
            out.per_take.extend({**row, **r} for r in take_rows(test_ds, per_take))
    return out


def floor_rows(
    store: GraphStore, tasks: Sequence[str] | None = None, subjects: Sequence[str] | None = None
) -> list[dict]:
    """One row per (floor, held-out subject): the floors fitted on the fold's training takes
    and scored on its test takes (seed -1: they have none)."""
    return floor_scores(store, tasks, subjects).rows


class CVRun(NamedTuple):
    """One training run of the grid: a model, a held-out subject and a seed."""

    model: str
    subject: str
    seed: int


def check_subjects(store: GraphStore, subjects: Sequence[str] | None) -> list[str]:
    """The held-out subjects (default: every subject of the shards); refuses shards with one."""
    subjects = list(subjects or store.meta.split["subjects"])
    if len(subjects) < 2 and subjects == list(store.meta.split["subjects"]):
        raise InputError(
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
    """``OUT/<model>/<subject>/seed<k>`` (the subject's ``/`` and a ``later:N`` fold's ``:``
    become ``_``)."""
    fold = run.subject.replace("/", "_").replace(":", "_")
    return Path(out) / run.model / fold / f"seed{run.seed}"


def run_cv_job(
    store: GraphStore,
    run: CVRun,
    folder: Path,
    cfg: TrainConfig = TrainConfig(),
    tasks: Sequence[str] | None = None,
    model_overrides: dict | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    job: dict | None = None,
) -> dict[str, float]:
    """One run of the grid in ``folder`` with ``cfg`` at the run's seed: the test metrics of a
    finished run, else train (or resume from ``last/``) and return them. With ``job`` (a
    :func:`~taskgraph_models.training.identity.job_record`) the folder's record is checked
    first, so a folder holding another job is refused instead of reused (a sweep checks its
    jobs itself before they reach a worker)."""
    if job is not None:
        check_job(folder, job)
    done = finished(folder)
    if done is not None:
        return done["test"]
    train, test = fold_takes(store, run.subject, tasks)
    norm = fold_normalisation(store, run.subject, train)
    res = train_run(store, train, test, run.model, folder, replace(cfg, seed=run.seed), norm,
                    model_overrides, on_step=on_step, on_epoch=on_epoch)  # fmt: skip
    return res.metrics


def cv_title(tasks: Sequence[str] | None, folds: Sequence[str], n_seeds: int) -> str:
    """The tables' title: the protocol, the tasks, the folds and the seeds."""
    what = ", ".join(tasks) if tasks else "all tasks"
    later = sorted({n for n in map(later_count, folds) if n is not None})
    if later and len(later) == len(folds):
        n = "/".join(map(str, later)) + (" recording" if later == [1] else " recordings")
        return (f"Later takes (each person's last {n} of each task tested, the "
                f"earlier ones fitted; {what}; {n_seeds} seeds)")  # fmt: skip
    return f"LOSO CV ({what}; {len(folds)} subjects x {n_seeds} seeds)"


def ensemble_scores_cv(
    store: GraphStore,
    runs: Sequence[CVRun],
    out: Path,
    tasks: Sequence[str] | None = None,
    device: str = "cpu",
) -> Scored:
    """Per (model, held-out subject) with two or more finished ``runs``: the seed ensemble of
    their ``final/`` bundles on the fold's test takes (seed -1), pooled and per test take."""
    groups: dict[tuple[str, str], list[CVRun]] = {}
    for r in runs:
        groups.setdefault((r.model, r.subject), []).append(r)
    scored = Scored([], [])
    for (model, subject), members in groups.items():
        if len(members) < 2:
            continue
        _, test = fold_takes(store, subject, tasks)
        paths = [run_dir(out, r) / "final" for r in sorted(members, key=lambda r: r.seed)]
        m, per_take = ensemble_scores(store, paths, test, subject, device=device)
        row = {"model": model + ENSEMBLE_SUFFIX, "subject": subject, "seed": -1}
        scored.rows.append({**row, **m})
        scored.per_take.extend({**row, **t} for t in per_take)
    return scored


def run_take_rows(
    store: GraphStore,
    runs: Sequence[CVRun],
    out: Path,
    tasks: Sequence[str] | None = None,
    device: str = "cpu",
) -> list[dict]:
    """One row per (finished run, test take): the ``test_per_take`` of the run's
    ``metrics.json``, or, for a run finished before that key existed, the per-take metrics of
    its ``final/`` bundle on the fold's test takes, computed here (not written back)."""
    vocab, window = Vocabulary.from_dict(store.meta.vocabulary), store.meta.window
    rows = []
    for r in runs:
        folder = run_dir(out, r)
        per_take = (finished(folder) or {}).get("test_per_take")
        if per_take is None:
            bundle = Bundle.from_pretrained(folder / "final", vocab, window)
            _, test = fold_takes(store, r.subject, tasks)
            ds = GraphWindows(store, test, bundle.standardiser.to_dict())
            dev = resolve_device(device)
            per_take = take_rows(ds, evaluate_per_take(bundle.model.to(dev), ds, device=dev))
        row = {"model": r.model, "subject": r.subject, "seed": r.seed}
        # a NaN metric reads back from JSON as null
        rows += [{**row, **{k: np.nan if v is None else v for k, v in t.items()}}
                 for t in per_take]  # fmt: skip
    return rows


def validation_rows(runs: Sequence[CVRun], out: Path) -> list[dict]:
    """The rows a recipe choice may read (``validation.csv``): per finished run its selected
    epoch's scores on its validation takes, and beside it every floor fitted on its fit takes
    and scored on the same validation takes (``floor:<kind>``, with the run's seed, as the
    validation takes may differ by seed). A run without validation gives no row."""
    rows = []
    for r in runs:
        done = finished(run_dir(out, r)) or {}
        history, epoch = done.get("history") or [], done.get("best_epoch")
        entry = next((h for h in history if h.get("epoch") == epoch and "val" in h), None)
        if entry is None:
            continue
        row = {"subject": r.subject, "seed": r.seed, "validation": done.get("validation", ""),
               "epoch": epoch}  # fmt: skip
        val = {k: v for k, v in entry["val"].items() if k != "loss"}
        rows.append({"model": r.model, **row, **val, "loss": entry["val"].get("loss")})
        for kind, m in (done.get("val_floors") or {}).items():
            rows.append({"model": f"{FLOOR_PREFIX}{kind}", **row, **m})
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
    fold's seed ensemble: :func:`ensemble_scores_cv`); writes the tables and the plot (``missing``:
    runs without a result, listed in the summary), and the same rows per test take
    (``per_take.csv``, ``per_take.md``: :func:`floor_scores`, :func:`run_take_rows`,
    :func:`ensemble_scores_cv`). Returns the pooled rows."""
    floors = floor_scores(store, tasks, subjects)
    runs = [r for r, _ in results]
    rows = floors.rows + [{"model": r.model, "subject": r.subject, "seed": r.seed, **m}
                          for r, m in results]  # fmt: skip
    per_take = floors.per_take + run_take_rows(store, runs, out, tasks, device)
    if ensemble:
        ens = ensemble_scores_cv(store, runs, out, tasks, device)
        rows, per_take = rows + ens.rows, per_take + ens.per_take
    df = pd.DataFrame(rows)
    if len(df):
        write_results(df, Path(out), cv_title(tasks, subjects, n_seeds), missing,
                      per_take=pd.DataFrame(per_take),
                      validation=pd.DataFrame(validation_rows(runs, out)))  # fmt: skip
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
    shards: Path | None = None,
    recipe: str = "default",
    settings: dict | None = None,
) -> pd.DataFrame:
    """Run (or resume) every fold and seed of every model, one after another in this process;
    write the tables and the plot (``taskgraph sweep`` runs the same grid on an executor).
    ``ensemble``: add each fold's seed ensemble (:func:`ensemble_scores_cv`). Every run folder
    records its job (``shards``, the folder the store was read from, ``recipe`` and
    ``settings`` go into it) and a folder holding another job is refused
    (:mod:`.identity`)."""
    out = Path(out)
    subjects = check_subjects(store, subjects)
    results = []
    runs = cv_runs(store, models, seeds, tasks, subjects)
    jobs = {run: job_record(store=store, shards=shards or out, model=run.model,
                            subject=run.subject, seed=run.seed, tasks=tasks,
                            train=to_dict(replace(cfg, seed=run.seed)),
                            model_overrides=model_overrides, recipe=recipe,
                            settings=settings, run_dir=run_dir(out, run))
            for run in runs}  # fmt: skip
    for run in runs:  # every folder checked before any trains: a stale one fails fast
        check_job(run_dir(out, run), jobs[run])
    for run in runs:
        folder = run_dir(out, run)
        if on_run:
            on_run(*run, "skipped" if finished(folder) is not None else "training")
        # its record was checked and written above, with every other folder's
        metrics = run_cv_job(store, run, folder, cfg, tasks, model_overrides, on_step)
        if on_run:
            on_run(*run, "done")
        results.append((run, metrics))
    return aggregate(store, results, out, tasks, subjects, len(seeds), ensemble=ensemble,
                     device=cfg.device)  # fmt: skip
