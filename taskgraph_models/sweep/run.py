"""Run a sweep: prepare the output, run the jobs on an executor, aggregate.

``OUT/sweep.json`` records the planned jobs; every job's run folder gets ``job.json``
(:func:`~.jobs.record`). Without ``resume`` an output that already holds a sweep is refused;
with it, finished jobs are skipped and the others resume from their ``last/`` epoch on either
executor (the run folders are the state, so a sweep begun on one executor can be resumed on
the other). After the run, every experiment is aggregated by ``cv.aggregate`` into
``OUT/<experiment>/`` (``results.csv``, ``results.json``, ``summary.md`` with the floors and the
missing jobs, ``results.png``), and ``OUT/jobs.csv`` / ``jobs.md`` list every job's state,
retries and error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import read_store
from bimacs_pipeline.io import atomic_write_bytes, atomic_write_json
from taskgraph_models.sweep.jobs import Outcome, Sweep, record
from taskgraph_models.sweep.local import run_local
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.training.cv import aggregate
from taskgraph_models.training.trainer import finished

STATE = "sweep.json"
Executor = Literal["local", "ray"]


@dataclass
class SweepReport:
    outcomes: dict[str, Outcome]  # job id -> how it ended
    tables: dict[str, pd.DataFrame]  # experiment name -> its results rows (floors first)
    jobs_table: pd.DataFrame

    @property
    def failed(self) -> list[str]:
        return [j for j, o in self.outcomes.items() if o.state == "failed"]


def prepare(sweep: Sweep, resume: bool) -> None:
    """Refuse an output holding another sweep unless resuming; record every job."""
    state = sweep.out / STATE
    if state.exists() and not resume:
        raise BimacsError(f"{state}: {sweep.out} holds a sweep already; pass --resume to "
                          "skip its finished jobs and resume the others, or use another "
                          "out")  # fmt: skip
    ids = [j.id for j in sweep.jobs]
    if len(set(ids)) != len(ids):
        raise BimacsError(f"{sweep.out}: two jobs share a run folder; give experiments "
                          "distinct names")  # fmt: skip
    for job in sweep.jobs:
        record(job, resume)
    atomic_write_json(state, {
        "experiments": [{"name": e.name, "out": str(e.out), "shards": str(e.shards),
                         "tasks": e.tasks, "subjects": e.subjects, "seeds": e.seeds}
                        for e in sweep.experiments],
        "jobs": [j.to_dict() for j in sweep.jobs],
        "max_failures": sweep.max_failures,
    })  # fmt: skip


def run_sweep(
    sweep: Sweep,
    executor: Executor = "local",
    resume: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
    monitor: Monitor | None = None,
    workers: int | None = None,
) -> SweepReport:
    """Run (or resume) every job of ``sweep`` and aggregate; a failed job is reported, not
    raised (``SweepReport.failed``). ``workers``: local jobs at once (None: as many as the
    cores hold, :func:`~.local.local_workers`)."""
    if executor not in ("local", "ray"):
        raise ValueError(f"unknown executor {executor!r}; local or ray")
    prepare(sweep, resume)
    jobs = sweep.jobs
    outcomes = {j.id: Outcome("skipped") for j in jobs if finished(Path(j.run_dir)) is not None}
    pending = [j for j in jobs if j.id not in outcomes]
    monitor = monitor or Monitor([j.id for j in jobs])
    with monitor:
        for jid in outcomes:
            monitor.event(jid, "skipped")
        if executor == "local":
            outcomes |= run_local(pending, sweep.max_failures, monitor, workers)
        else:
            try:
                from taskgraph_models.sweep.ray_executor import run_ray
            except ImportError as e:
                msg = f"--executor ray needs Ray: pip install -e '.[ray]' ({e})"
                raise BimacsError(msg) from None
            outcomes |= run_ray(pending, sweep.max_failures, monitor, sweep.out, address,
                                num_cpus, resume)  # fmt: skip
    return SweepReport(outcomes, aggregate_sweep(sweep, outcomes), jobs_table(sweep, outcomes))


def aggregate_sweep(sweep: Sweep, outcomes: dict[str, Outcome]) -> dict[str, pd.DataFrame]:
    """Every experiment's tables from its finished run folders (``cv.aggregate``, or Table I's
    ``finetune.table_one_rows``); the jobs without a result listed as missing."""
    from taskgraph_models.training.finetune import table_one_rows

    tables = {}
    for e in sweep.experiments:
        results, missing = [], []
        for j in e.jobs:
            done = finished(Path(j.run_dir))
            if done is not None:
                results.append((j, done["test"]))
            else:
                o = outcomes.get(j.id, Outcome("failed", "not run"))
                missing.append(f"{j.id}: {o.error or o.state}")
        store = read_store(e.shards)
        if e.kind == "finetune":
            by_row = {(j.model, j.seed): m for j, m in results}
            tables[e.name] = table_one_rows(e.checkpoint, store, by_row, e.seeds, e.out,
                                            missing=missing)  # fmt: skip
        else:
            runs = [(j.run, m) for j, m in results]
            tables[e.name] = aggregate(store, runs, e.out, e.tasks, e.subjects, len(e.seeds),
                                       missing, ensemble=e.ensemble)  # fmt: skip
    return tables


def jobs_table(sweep: Sweep, outcomes: dict[str, Outcome]) -> pd.DataFrame:
    """``OUT/jobs.csv`` and ``OUT/jobs.md``: one row per job with its state, retries, error."""
    rows = [{"job": j.id, "experiment": j.experiment, "model": j.model, "subject": j.subject,
             "seed": j.seed, "state": outcomes[j.id].state, "retries": outcomes[j.id].retries,
             "error": outcomes[j.id].error, "run_dir": j.run_dir}
            for j in sweep.jobs]  # fmt: skip
    df = pd.DataFrame(rows)
    atomic_write_bytes(sweep.out / "jobs.csv", df.to_csv(index=False).encode())
    counts = df["state"].value_counts().to_dict() if len(df) else {}
    lines = [f"# Sweep jobs ({', '.join(f'{k} {v}' for k, v in counts.items())})", "",
             "| job | state | retries | error |", "|---|---|---|---|"]  # fmt: skip
    lines += [f"| {r.job} | {r.state} | {r.retries} | {r.error} |" for r in df.itertuples()]
    atomic_write_bytes(sweep.out / "jobs.md", ("\n".join(lines) + "\n").encode())
    return df
