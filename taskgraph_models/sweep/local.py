"""The local executor: a sweep's jobs one after another in this process (the default).

It needs nothing beyond the base install. A job that raises is retried up to ``max_failures``
times (each retry resumes from the run's ``last/``, as a rerun would), then counted as failed
with its error while the other jobs go on; Ctrl-C stops the sweep (a rerun with ``--resume``
continues it).
"""

from __future__ import annotations

from collections.abc import Sequence

from taskgraph_models.sweep.jobs import Job, Outcome, epoch_info, one_line, run_job
from taskgraph_models.sweep.monitor import Monitor


def run_local(jobs: Sequence[Job], max_failures: int, monitor: Monitor) -> dict[str, Outcome]:
    out: dict[str, Outcome] = {}
    for job in jobs:
        retries = 0
        monitor.event(job.id, "running")
        while True:
            try:
                run_job(job, on_epoch=lambda e, j=job: monitor.event(j.id, "epoch", epoch_info(e)))
            except Exception as e:  # a job's failure is reported, never the sweep's end
                if retries < max_failures:
                    retries += 1
                    monitor.event(job.id, "retrying", {"error": one_line(e)})
                    continue
                out[job.id] = Outcome("failed", one_line(e), retries)
                monitor.event(job.id, "failed", {"error": one_line(e)})
                break
            out[job.id] = Outcome("done", retries=retries)
            monitor.event(job.id, "done")
            break
    return out

