"""``taskgraph sweep`` and ``taskgraph cv --executor ray``: a grid of jobs on an executor
(registered on the app in :mod:`bimacs_taskgraph_cli.taskgraph`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from bimacs_taskgraph_cli.progress import QuietOpt
from bimacs_taskgraph_cli.settings_options import SettingsArgs, settings_options
from bimacs_taskgraph_cli.taskgraph_options import (
    AddressOpt,
    Executor,
    ExecutorOpt,
    JobsOpt,
    console,
    print_summary,
)
from taskgraph_models.recipes import Settings
from taskgraph_models.training.trainer import TrainConfig

if TYPE_CHECKING:
    from taskgraph_models.sweep.run import SweepReport

def cv_on_executor(shards: Path, out: Path, names: list[str], seeds: int, cfg: TrainConfig,
                   task: list[str] | None, subject: list[str] | None, executor: Executor,
                   address: str | None, overrides: dict | None = None, quiet: bool = False,
                   settings: Settings | None = None, workers: int | None = None,
                   cpus: int = 1) -> None:  # fmt: skip
    """``taskgraph cv --executor ray``, or locally with several runs at once (``workers``, each
    with ``cpus`` torch threads): the same grid as one sweep, with the job records the
    in-process cv writes; the tables (and, with the settings' ``ensemble``, each fold's seed
    ensemble) where cv puts them. Like cv it always resumes (finished runs are skipped)."""
    from taskgraph_models.sweep.jobs import cv_sweep
    from taskgraph_models.sweep.monitor import Monitor
    from taskgraph_models.sweep.run import run_sweep

    s = settings or Settings()
    plan = cv_sweep(shards, out, names, range(seeds), cfg, task, subject, overrides, cpus=cpus,
                    gpus=1.0 if cfg.device == "cuda" else 0.0, recipe_name=s.recipe,
                    settings=s.to_dict(), ensemble=s.ensemble)  # fmt: skip
    monitor = Monitor([j.id for j in plan.jobs], console, quiet=quiet)
    report = run_sweep(plan, executor.value, resume=True, address=address, monitor=monitor,
                       workers=workers)  # fmt: skip
    report_sweep(report, out, [out])


def report_sweep(report: SweepReport, out: Path, tables: list[Path]) -> None:
    for folder in tables:
        if (folder / "summary.md").exists():
            print_summary(folder / "summary.md")
    console.print(f"jobs: {out}/jobs.md, {out}/jobs.csv", soft_wrap=True)
    if report.failed:
        console.print(f"{len(report.failed)} job(s) failed: {', '.join(report.failed)}; "
                      "rerun with --resume to retry them", soft_wrap=True)  # fmt: skip
        raise typer.Exit(1)


@settings_options(config_file=False, exclude=("train.seed", "train.threads"),
                  report=("seeds", "ensemble"), pass_args=True)  # fmt: skip
def sweep(
    config: Annotated[Path, typer.Argument(help="sweep config (.toml, .yaml); see configs/")],
    settings_args: SettingsArgs,
    executor: ExecutorOpt = Executor.local,
    jobs: JobsOpt = None,
    address: AddressOpt = None,
    resume: Annotated[
        bool, typer.Option(help="skip finished jobs and resume the others from their last epoch")
    ] = False,
    out: Annotated[
        Path | None, typer.Option(help="output folder (default: the config's out)")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Run a sweep (experiments x models x held-out subjects x seeds) on an executor, with a
    live table of its jobs; every experiment's tables as `taskgraph cv` writes them. The
    settings options and --set override every experiment's own. Exit code 1 when a job failed
    for good (it is listed, with its error, in OUT/jobs.md)."""
    from taskgraph_models.sweep.config import load_config, with_overrides
    from taskgraph_models.sweep.jobs import plan_sweep
    from taskgraph_models.sweep.monitor import Monitor
    from taskgraph_models.sweep.run import run_sweep

    cfg = with_overrides(load_config(config), settings_args.given(), settings_args.recipe)
    plan = plan_sweep(cfg, config, out)
    console.print(f"{len(plan.jobs)} jobs in {len(plan.experiments)} experiment(s) -> {plan.out}",
                  soft_wrap=True)  # fmt: skip
    monitor = Monitor([j.id for j in plan.jobs], console, quiet=quiet)
    report = run_sweep(plan, executor.value, resume=resume, address=address, monitor=monitor,
                       workers=jobs)  # fmt: skip
    report_sweep(report, plan.out, [e.out for e in plan.experiments])
