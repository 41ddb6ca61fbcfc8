"""The local executor: a sweep's jobs on this machine, one after another in this process or
several at a time in worker processes (the default where the cores allow: :func:`local_workers`).

It needs nothing beyond the base install. With one worker the jobs run in this process; with
more, each job runs in a spawned worker process (a fresh interpreter: no state is shared
between jobs, as on Ray) with torch threads equal to its reserved CPUs, and the workers' epoch
reports reach the monitor through a queue. A job that raises is retried up to ``max_failures``
times (each retry resumes from the run's ``last/``, as a rerun would), then counted as failed
with its error while the other jobs go on; Ctrl-C stops the sweep and its workers (a rerun with
``--resume`` continues it).

Why several jobs at a time: a run of the models here does not use two cores well (the temporal
attention over H = 10 steps does not scale with threads, and validation, scoring, checkpoints
and plots are mostly serial), so two one-thread runs side by side finish a grid sooner than one
two-thread run after another (``docs/performance.md``, "Why one thread per job").
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from bimacs_pipeline.errors import BimacsError
from taskgraph_models.sweep.jobs import Job, Outcome, epoch_info, one_line, run_job
from taskgraph_models.sweep.monitor import Monitor

_events: mp.Queue | None = None  # a worker's end of the event queue (set by _init)


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


#: the environment variable that sets how many local jobs run at once where no option does
WORKERS_ENV = "TASKGRAPH_JOBS"


def local_workers(n_jobs: int, cpus_per_job: int = 1, workers: int | None = None) -> int:
    """How many of ``n_jobs`` jobs run at once: ``workers`` where given, else the environment's
    ``TASKGRAPH_JOBS``, else as many as the cores hold at ``cpus_per_job`` each; never more
    than there are jobs, at least one."""
    if workers is None and os.environ.get(WORKERS_ENV, "").strip():
        raw = os.environ[WORKERS_ENV]
        try:
            workers = int(raw)
        except ValueError:
            raise BimacsError(f"{WORKERS_ENV}={raw!r}: not a whole number of jobs") from None
        if not 1 <= workers <= 256:
            raise BimacsError(f"{WORKERS_ENV}={raw!r}: between 1 and 256 jobs at once")
    if workers is None:
        workers = cores() // max(cpus_per_job, 1)
    return max(1, min(workers, n_jobs))


def workers_for(jobs: Sequence[Job], workers: int | None = None) -> int:
    """:func:`local_workers` for ``jobs`` at the most CPUs any of them reserves."""
    return local_workers(len(jobs), max((j.cpus for j in jobs), default=1), workers)


def _init(events: mp.Queue) -> None:
    global _events
    _events = events


def _work(job: dict) -> dict[str, float]:
    """One job in a worker process; its epochs reported on the queue."""
    j = Job.from_dict(job)

    def on_epoch(entry: dict) -> None:
        if _events is not None:
            _events.put((j.id, "epoch", epoch_info(entry) | {"pid": os.getpid()}))

    return run_job(j, on_epoch=on_epoch)


def run_local(jobs: Sequence[Job], max_failures: int, monitor: Monitor,
              workers: int | None = 1) -> dict[str, Outcome]:  # fmt: skip
    """Run ``jobs`` here (``workers`` at a time; None: :func:`workers_for`); how each ended."""
    n = workers_for(jobs, workers)
    if n > 1:
        return _run_parallel(jobs, max_failures, monitor, n)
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


def _drain(events: mp.Queue, monitor: Monitor) -> None:
    while True:
        try:
            jid, kind, info = events.get_nowait()
        except queue_mod.Empty:
            return
        monitor.event(jid, kind, info)


def _run_parallel(jobs: Sequence[Job], max_failures: int, monitor: Monitor,
                  n: int) -> dict[str, Outcome]:  # fmt: skip
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no forked torch state
    events = ctx.Queue()

    def new_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(n, mp_context=ctx, initializer=_init, initargs=(events,))

    out: dict[str, Outcome] = {}
    retries = {j.id: 0 for j in jobs}
    running: dict[Future, Job] = {}
    todo = list(jobs)
    pool = new_pool()
    try:
        while todo or running:
            while todo and len(running) < n:  # queued jobs wait here, not in the pool
                job = todo.pop(0)
                running[pool.submit(_work, job.to_dict())] = job
                monitor.event(job.id, "running")
            done, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            _drain(events, monitor)
            broken = False
            for fut in done:
                job = running.pop(fut)
                error = fut.exception()
                broken |= isinstance(error, BrokenProcessPool)  # a worker died (killed, OOM)
                if error is None:
                    out[job.id] = Outcome("done", retries=retries[job.id])
                    monitor.event(job.id, "done")
                elif retries[job.id] < max_failures:
                    retries[job.id] += 1
                    monitor.event(job.id, "retrying", {"error": one_line(error)})
                    todo.insert(0, job)
                else:
                    out[job.id] = Outcome("failed", one_line(error), retries[job.id])
                    monitor.event(job.id, "failed", {"error": one_line(error)})
            if broken:  # every job of the broken pool has failed with it; go on in a new one
                pool.shutdown(wait=False, cancel_futures=True)
                pool = new_pool()
        _drain(events, monitor)
    except BaseException:  # Ctrl-C: stop the workers too; what finished is on disk
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out
