"""The Ray executor: a sweep's jobs as Ray Tune trials, in parallel, retried, restorable.

Installed with ``pip install -e ".[ray]"``; only this module imports Ray (an import contract
checks it), so the local executor and the rest of the toolkit never need it.

* **One trial per job.** ``param_space`` is a grid over the jobs (plain dicts); each trial gets
  the job's resources (``tune.with_resources``: its CPUs and GPUs), and torch in it as many
  threads as it reserved CPUs. The trial calls :func:`~.jobs.run_job`, the function the local
  executor calls, so a job computes the same on either (tested).
* **Per-epoch reports.** The trainer's ``on_epoch`` hook calls ``tune.report`` with the epoch's
  losses and the worker's pid and host.
* **Checkpoints are the project's run folders.** Each report hands Tune the run's ``last/``
  bundle (weights + optimizer state, written before the hook runs); Tune keeps the newest copy
  in its experiment folder. The run folder itself stays the truth: a retried trial resumes from
  ``RUN/last`` (``train_run`` always does), and only a worker that does not see the run folder
  (a node without the shared storage) first copies Tune's checkpoint back to ``RUN/last``.
* **Failures.** ``FailureConfig(max_failures)`` restarts a trial whose worker died or whose job
  raised; after that it is reported failed with its error, never dropped.
* **Restore.** The Tune experiment lives in ``OUT/.tune/<name>``; ``--resume`` restores it with
  ``Tuner.restore`` (unfinished and errored trials resume) when it holds every job still to
  run, else starts a new experiment with those jobs. Finished jobs are skipped before Ray is
  asked to do anything.
"""

from __future__ import annotations

import logging
import os
import platform
import re
import shutil
from collections.abc import Sequence
from pathlib import Path

import orjson
import ray
from ray import tune

from bimacs_pipeline.io import atomic_write_bytes
from taskgraph_models.bundle import CONFIG
from taskgraph_models.sweep.jobs import Job, Outcome, epoch_info, run_job
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.training.trainer import finished

#: the object store holds only the job specs (the workers read the shards from disk)
OBJECT_STORE_BYTES = 200 * 2**20
TUNE_DIR = ".tune"

_monitor: Monitor | None = None  # the driver's monitor; the callback (pickled by Tune) finds it


def _trainable(config: dict) -> None:
    """One job as a Tune function trainable."""
    job = Job.from_dict(config["job"])
    folder = Path(job.run_dir)
    last = folder / "last"
    ck = tune.get_checkpoint()
    if ck is not None and finished(folder) is None and not (last / CONFIG).exists():
        with ck.as_directory() as d:  # a node that does not see the run folder
            shutil.copytree(d, last, dirs_exist_ok=True)
    where = {"pid": os.getpid(), "node": platform.node()}

    def on_epoch(entry: dict) -> None:
        tune.report(epoch_info(entry) | where,
                    checkpoint=tune.Checkpoint.from_directory(str(last)))  # fmt: skip

    metrics = run_job(job, on_epoch=on_epoch)
    tune.report({"done": 1, **where, **{f"test_{k}": v for k, v in metrics.items()}})


def _job_id(trial: object) -> str:
    return Job.from_dict(trial.config["job"]).id  # type: ignore[attr-defined]


def _error(trial: object) -> str:
    """The last line of a trial's error (its exception type and message) and the file that
    holds the whole traceback."""
    path = getattr(trial, "error_file", None)
    text = Path(path).read_text(errors="replace") if path and Path(path).exists() else ""
    lines = [x.strip() for x in text.splitlines() if x.strip()]
    if not lines:
        return "the trial failed (no error recorded)"
    return f"{lines[-1]} (traceback: {path})"


class _Events(tune.Callback):
    """Tune's trial events, forwarded to the driver's :class:`Monitor`."""

    def _send(self, trial: object, what: str, info: dict | None = None) -> None:
        if _monitor is not None:
            _monitor.event(_job_id(trial), what, info)

    def on_trial_start(self, iteration, trials, trial, **info) -> None:
        self._send(trial, "running")

    def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
        if "epoch" in result:
            keys = ("epoch", "loss", "val_loss", "val_a_next", "pid", "node")
            self._send(trial, "epoch", {k: result[k] for k in keys if k in result})

    def on_trial_recover(self, iteration, trials, trial, **info) -> None:
        self._send(trial, "retrying", {"error": _error(trial)})

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        self._send(trial, "failed", {"error": _error(trial)})

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        self._send(trial, "done")


def _dirname(trial: object) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", _job_id(trial))[:100] + f"_{trial.trial_id}"  # type: ignore[attr-defined]


def _resources(config: dict) -> dict[str, float]:
    return {"cpu": config["job"]["cpus"], "gpu": config["job"]["gpus"]}


def _experiment(root: Path, jobs: Sequence[Job], resume: bool) -> tuple[str, bool]:
    """The Tune experiment to run: (name, restore?). The latest one is restored when it holds
    every job still to run; else a new one is numbered after it."""
    index = root / "experiments.json"
    known = orjson.loads(index.read_bytes()) if index.exists() else {}
    want = {j.id for j in jobs}
    if resume and known:
        name = list(known)[-1]
        if want <= set(known[name]) and tune.Tuner.can_restore(str(root / name)):
            return name, True
    name = f"sweep-{len(known) + 1}"
    known[name] = sorted(want)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(index, orjson.dumps(known, option=orjson.OPT_INDENT_2))
    return name, False


def _tuner(trainable: object, jobs: Sequence[Job], root: Path, name: str, restore: bool,
           max_failures: int) -> tune.Tuner:  # fmt: skip
    if restore:
        return tune.Tuner.restore(str(root / name), trainable, resume_unfinished=True,
                                  resume_errored=True)  # fmt: skip
    return tune.Tuner(
        trainable,
        param_space={"job": tune.grid_search([j.to_dict() for j in jobs])},
        # a fresh worker process per job: a reused one kept each finished job's memory
        # (measured: 1.3 GB per MPNN job here, a reused worker grew to 4.5 GB after three
        # jobs); the cost is a torch import per job, seconds against a job's minutes
        tune_config=tune.TuneConfig(trial_dirname_creator=_dirname, reuse_actors=False),
        run_config=tune.RunConfig(
            name=name,
            storage_path=str(root),
            failure_config=tune.FailureConfig(max_failures=max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
            callbacks=[_Events()],
            verbose=0,
        ),
    )


def _errors(grid: tune.ResultGrid) -> dict[str, str]:
    out = {}
    for result in grid:
        if result.error is not None:
            jid = Job.from_dict(result.config["job"]).id
            out[jid] = " ".join(str(result.error).split())[-300:]
    return out


def run_ray(
    jobs: Sequence[Job],
    max_failures: int,
    monitor: Monitor,
    out: Path,
    address: str | None = None,
    num_cpus: int | None = None,
    resume: bool = False,
) -> dict[str, Outcome]:
    """Run ``jobs`` on Ray: the cluster at ``address``, or a local one started here with
    ``num_cpus`` CPUs (default: all) that is shut down afterwards."""
    global _monitor
    if not jobs:
        return {}
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
        else:
            ray.init(num_cpus=num_cpus, object_store_memory=OBJECT_STORE_BYTES,
                     include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING")  # fmt: skip
    # a checkpoint every epoch is the point (the run's last/); Tune warns about it otherwise
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # the live table replaces Tune's output
    root = (Path(out) / TUNE_DIR).resolve()
    trainable = tune.with_resources(_trainable, _resources)
    _monitor = monitor
    tune_log = logging.getLogger("ray.tune")
    level = tune_log.level
    tune_log.setLevel(logging.CRITICAL)  # errors reach the monitor and jobs.md, with their file
    errors: dict[str, str] = {}
    try:
        name, restore = _experiment(root, jobs, resume)
        errors = _errors(_tuner(trainable, jobs, root, name, restore, max_failures).fit())
        # a restored experiment does not rerun a trial it counts as finished: a job whose run
        # folder is unfinished all the same (e.g. deleted by hand) runs in a new experiment
        left = [j for j in jobs if j.id not in errors and finished(Path(j.run_dir)) is None]
        if restore and left:
            name, _ = _experiment(root, left, resume=False)
            errors |= _errors(_tuner(trainable, left, root, name, False, max_failures).fit())
    finally:
        tune_log.setLevel(level)
        _monitor = None
        if started:
            ray.shutdown()
    for jid, s in monitor.jobs.items():
        if s.state == "failed" and s.error:
            errors[jid] = s.error
    outcomes = {}
    for j in jobs:
        retries = monitor.jobs[j.id].retries if j.id in monitor.jobs else 0
        if finished(Path(j.run_dir)) is not None:
            outcomes[j.id] = Outcome("done", retries=retries)
        else:
            outcomes[j.id] = Outcome("failed", errors.get(j.id, "ended without a result"),
                                     retries)  # fmt: skip
    return outcomes
