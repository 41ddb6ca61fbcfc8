"""A sweep's jobs: expansion of the config, their identity on disk, one job's run.

A job is one run of ``taskgraph cv``'s grid (:class:`~taskgraph_models.training.cv.CVRun`) plus
what makes it self-contained on any worker: the shards' absolute path, the task set, the full
training config and model overrides, its resources and its run folder. It is plain data (JSON)
so that Ray ships it to a worker and ``job.json`` in the run folder records it: a rerun with
``--resume`` refuses a run folder whose job differs (another config would mix two runs;
:mod:`taskgraph_models.training.identity` is that check, shared with ``taskgraph cv`` and
``train``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from bimacs_pipeline.config_io import from_dict, to_dict
from bimacs_pipeline.errors import BimacsError, UnknownNameError
from bimacs_pipeline.graphs import read_store
from taskgraph_models.recipes import recipe
from taskgraph_models.sweep.config import Resolved, SweepConfig, resolved
from taskgraph_models.training.cv import CVRun, check_subjects, cv_runs, run_cv_job, run_dir
from taskgraph_models.training.identity import (
    RESULTS_VERSION,
    check_job,
    checkpoint_digest,
    shards_fingerprint,
)
from taskgraph_models.training.trainer import TrainConfig

JOB_FILE = "job.json"


@dataclass(frozen=True)
class Job:
    """One training run of a sweep (all fields JSON-able)."""

    experiment: str  # "" for `taskgraph cv --executor ray` (one unnamed experiment)
    shards: str  # absolute
    tasks: list[str] | None
    model: str  # finetune: the Table I row (target_only, finetuned)
    subject: str  # finetune: ""
    seed: int
    train: dict[str, Any]  # TrainConfig fields (seed and threads are set per job)
    model_overrides: dict[str, Any]
    cpus: int
    gpus: float
    run_dir: str  # absolute
    kind: str = "cv"  # or "finetune"
    checkpoint: str | None = None  # finetune: the pretrained bundle (absolute)
    recipe: str = "default"  # the named recipe the settings start from
    shards_fingerprint: str = ""  # the shards' content (training.identity)
    results_version: int = RESULTS_VERSION
    settings: dict[str, Any] | None = None  # the resolved Settings.to_dict(), for reruns
    checkpoint_digest: str = ""  # finetune: the pretrained bundle's (training.identity)

    @property
    def id(self) -> str:
        subject = f"{self.subject.replace('/', '_')}/" if self.subject else ""
        run = f"{self.model}/{subject}seed{self.seed}"
        return f"{self.experiment}/{run}" if self.experiment else run

    @property
    def run(self) -> CVRun:
        return CVRun(self.model, self.subject, self.seed)

    def train_config(self) -> TrainConfig:
        """The run's TrainConfig: its seed, and torch threads equal to its reserved CPUs."""
        return replace(from_dict(TrainConfig, self.train), seed=self.seed, threads=self.cpus)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Job:
        return cls(**d)


@dataclass
class Experiment:
    """One cross-validation of the sweep: where its tables go and what it aggregates."""

    name: str
    out: Path
    shards: Path
    tasks: list[str] | None
    subjects: list[str]
    seeds: list[int]
    jobs: list[Job] = field(default_factory=list)
    kind: str = "cv"
    checkpoint: Path | None = None
    ensemble: bool = True  # also score each fold's seed ensemble (cv.aggregate)


@dataclass
class Sweep:
    out: Path
    experiments: list[Experiment]
    max_failures: int = 2

    @property
    def jobs(self) -> list[Job]:
        return [j for e in self.experiments for j in e.jobs]


def train_dict(recipe_name: str, overrides: dict[str, Any], gpus: float) -> dict[str, Any]:
    """The full TrainConfig of an experiment as a dict: the recipe's, then the overrides; a
    job that reserves a GPU trains on cuda unless the config says."""
    base = recipe(recipe_name).settings.train
    d = to_dict(replace(base, **overrides))
    if gpus > 0 and "device" not in overrides:
        d["device"] = "cuda"
    return d


def plan_experiment(
    name: str,
    out: Path,
    shards: Path,
    tasks: Sequence[str] | None,
    r: Resolved,
) -> Experiment:
    """Expand one experiment into its jobs (``cv.cv_runs``: models x folds x seeds)."""
    shards = Path(shards).resolve()
    store = read_store(shards)
    subjects = check_subjects(store, r.subjects)
    tasks = list(tasks) if tasks else None
    train = train_dict(r.recipe, r.train, r.resources.gpus)
    model = r.model
    fp = shards_fingerprint(store)
    exp = Experiment(name, Path(out).resolve(), shards, tasks, subjects, r.seeds,
                     ensemble=r.ensemble)  # fmt: skip
    for run in cv_runs(store, r.models, r.seeds, tasks, subjects):
        exp.jobs.append(Job(name, str(shards), tasks, run.model, run.subject, run.seed,
                            train | {"seed": run.seed}, model, r.resources.cpus,
                            r.resources.gpus, str(run_dir(exp.out, run)), recipe=r.recipe,
                            shards_fingerprint=fp))  # fmt: skip
    return exp


def plan_finetune(name: str, out: Path, shards: Path, checkpoint: Path, r: Resolved) -> Experiment:
    """The finetuning protocol's jobs: target only and finetuned per seed (``OUT/<row>/seed<k>``;
    the pretrained row and the floors need no training and come with the aggregation)."""
    from taskgraph_models.training.finetune import ARMS

    shards, checkpoint = Path(shards).resolve(), Path(checkpoint).resolve()
    if not (checkpoint / "config.json").exists():
        raise BimacsError(f"{checkpoint}: no pretrained bundle (config.json) here; train it "
                          "first (a finetune experiment needs it when the sweep is "
                          "planned)")  # fmt: skip
    fp = shards_fingerprint(read_store(shards))  # refuses a folder that is not a shard set
    train = train_dict(r.recipe, r.train, r.resources.gpus)
    exp = Experiment(name, Path(out).resolve(), shards, None, [], r.seeds, kind="finetune",
                     checkpoint=checkpoint)  # fmt: skip
    for seed in r.seeds:
        for arm in ARMS:
            exp.jobs.append(Job(name, str(shards), None, arm, "", seed,
                                train | {"seed": seed}, {}, r.resources.cpus,
                                r.resources.gpus, str(exp.out / arm / f"seed{seed}"),
                                "finetune", str(checkpoint), recipe=r.recipe,
                                shards_fingerprint=fp,
                                checkpoint_digest=checkpoint_digest(checkpoint)))  # fmt: skip
    return exp


def plan_sweep(cfg: SweepConfig, config_path: Path, out: Path | None = None) -> Sweep:
    """Every experiment of the config expanded; paths relative to the config file."""
    base = Path(config_path).resolve().parent
    if out is None:
        if cfg.out is None:
            raise BimacsError(f"{config_path}: no `out` in the config; pass --out")
        out = base / cfg.out
    out = Path(out).resolve()
    exps = []
    for e in cfg.experiment:
        try:
            exps.append(
                plan_experiment(e.name, out / e.name, base / e.shards, e.tasks, resolved(cfg, e))
                if e.kind == "cv" else
                plan_finetune(e.name, out / e.name, base / e.shards, base / e.checkpoint,
                              resolved(cfg, e)))  # fmt: skip
        except UnknownNameError as err:  # a held-out subject the experiment's shards lack
            raise UnknownNameError(f"{config_path}: experiment {e.name!r}: {err}") from None
    return Sweep(out, exps, cfg.max_failures)


def record(job: Job, resume: bool) -> None:
    """Write ``job.json`` in the job's run folder, or check the one there
    (:func:`~taskgraph_models.training.identity.check_job`, the one identity every command
    uses): the same job may resume, another is refused naming what differs."""
    check_job(Path(job.run_dir), job.to_dict(), resume)


def run_job(
    job: Job,
    on_epoch: Callable[[dict], None] | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
) -> dict[str, float]:
    """Run (or resume, or skip when finished) one job where this process runs; the test
    metrics. Both executors call this, so a job computes the same on either."""
    store = read_store(Path(job.shards))
    if job.kind == "finetune":
        from taskgraph_models.training.finetune import run_arm

        return run_arm(Path(job.checkpoint), store, job.model, Path(job.run_dir),
                       job.train_config(), on_step=on_step, on_epoch=on_epoch)  # fmt: skip
    return run_cv_job(store, job.run, Path(job.run_dir), job.train_config(), job.tasks,
                      job.model_overrides, on_step=on_step, on_epoch=on_epoch)  # fmt: skip


@dataclass
class Outcome:
    """How a job ended in this run: ``done``, ``skipped`` (finished before) or ``failed`` (for
    good: after ``max_failures`` retries), with the error and the retries it took."""

    state: str
    error: str = ""
    retries: int = 0


def one_line(e: BaseException) -> str:
    """An exception as one line: its type and message."""
    msg = " ".join((str(e) or "").split())
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def epoch_info(entry: dict) -> dict:
    """What an epoch reports: its number, train loss and (with validation) validation loss and
    a_{t+1} accuracy, flat (Ray Tune's metrics are a flat dict)."""
    info = {"epoch": entry["epoch"], "loss": entry["loss"], "seconds": entry["seconds"]}
    if "val" in entry:
        info |= {"val_loss": entry["val"]["loss"], "val_a_next": entry["val"]["a_next"]}
    return info


def cv_sweep(
    shards: Path,
    out: Path,
    models: Sequence[str],
    seeds: Sequence[int],
    cfg: TrainConfig,
    tasks: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
    model_overrides: dict[str, Any] | None = None,
    cpus: int = 1,
    gpus: float = 0.0,
    max_failures: int = 2,
    recipe_name: str = "default",
    settings: dict[str, Any] | None = None,
    ensemble: bool = True,
) -> Sweep:
    """``taskgraph cv``'s grid as a one-experiment sweep whose tables and run folders sit where
    ``taskgraph cv`` puts them (``OUT/<model>/<subject>/seed<k>``), with the job records the
    local ``taskgraph cv`` writes (either may resume the other's folders)."""
    from taskgraph_models.sweep.config import JOB_FIELDS, Resources

    train = {k: v for k, v in to_dict(cfg).items() if k not in JOB_FIELDS}
    r = Resolved(list(models), list(seeds), list(subjects) if subjects else None, recipe_name,
                 train, dict(model_overrides or {}), Resources(cpus=cpus, gpus=gpus),
                 ensemble)  # fmt: skip
    exp = plan_experiment("", out, shards, tasks, r)
    for j in range(len(exp.jobs)):
        exp.jobs[j] = replace(exp.jobs[j], settings=settings)
    return Sweep(Path(out).resolve(), [exp], max_failures)
