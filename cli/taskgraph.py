"""``taskgraph``: the model zoo's command line.

Every command reports errors through :mod:`bimacs_taskgraph_cli.errors`: what the user caused
(the project's ``BimacsError`` and its subclasses, a path that cannot be read, a bad option) is
one line ``error: <file or option>: <problem>`` with exit code 2; anything else is one line
naming an internal error, exit code 3; ``taskgraph --debug <command>`` shows the traceback.
The settings of ``train``, ``cv``, ``finetune``, ``sweep`` and ``plan-eval`` are the options
of :mod:`bimacs_taskgraph_cli.settings_options` (a recipe, a file, ``--set``, one option per
config field).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from bimacs_pipeline.config_io import to_dict
from bimacs_taskgraph_cli import taskgraph_reproduce, taskgraph_robot, taskgraph_sweep
from bimacs_taskgraph_cli.errors import Commands
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt
from bimacs_taskgraph_cli.settings_options import SettingsArgs, settings_options
from bimacs_taskgraph_cli.taskgraph_options import (
    AddressOpt,
    Device,
    DeviceOpt,
    EpochNotes,
    Executor,
    ExecutorOpt,
    JobsOpt,
    LaterTakesOpt,
    ModelName,
    OutOpt,
    ShardsOpt,
    console,
    fail,
    fold_keys,
    model_names,
    print_summary,
)
from bimacs_taskgraph_cli.taskgraph_sweep import cv_on_executor
from taskgraph_models.recipes import Settings


class _Commands(Commands):
    """The command group: every command's errors as :mod:`bimacs_taskgraph_cli.errors`
    reports them (one line, exit code 2 or 3; ``taskgraph --debug``: the traceback)."""

    program = "taskgraph"



app = typer.Typer(
    cls=_Commands,
    help="Task-graph models: training, cross-validation, finetuning, export.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help="show the traceback of an error instead of one line")
    ] = False,
) -> None:
    """Task-graph models: training, cross-validation, finetuning, export."""


@app.command()
def version() -> None:
    """Print the toolkit version."""
    from taskgraph_models import __version__

    typer.echo(__version__)


@app.command()
def models() -> None:
    """The registered models: parameters (KIT vocabulary, paper settings) and what they encode."""
    from taskgraph_models.models import parameter_table

    table = Table(title="model zoo (KIT vocabulary, paper settings)")
    for col in ("name", "parameters", "paper", "difference", "encodes"):
        table.add_column(
            col, justify="right" if col in ("parameters", "paper", "difference") else "left"
        )
    for r in parameter_table():
        table.add_row(
            r["name"],
            f"{r['parameters']:,}",
            f"{r['paper']:,}",
            f"{100 * r['difference']:+.1f}%",
            r["encodes"],
        )
    Console(width=max(Console().width, 120)).print(table)



@app.command()
@settings_options(exclude=("train.seed",), report=("seeds", "ensemble"))
def cv(
    shards: ShardsOpt,
    out: OutOpt,
    settings: Settings,
    model: Annotated[
        list[ModelName], typer.Option(help="model(s); repeat the option, or 'all'")
    ] = [ModelName.mpnn],  # noqa: B006
    task: Annotated[
        list[str] | None, typer.Option(help="restrict to task(s) (single-task)")
    ] = None,
    subject: Annotated[
        list[str] | None, typer.Option(help="only these held-out subjects (or folds later:N)")
    ] = None,
    later_takes: LaterTakesOpt = None,
    quiet: QuietOpt = False,
    executor: ExecutorOpt = Executor.local,
    jobs: JobsOpt = None,
    address: AddressOpt = None,
) -> None:
    """Leave-one-subject-out cross-validation over subjects and seeds with the recipe's
    settings (default: the best measured), beside the trivial floors of every fold and, with
    several seeds, each fold's seed ensemble; tables and a plot. `--later-takes N`: one fold
    instead, testing every person's last N recordings of each task. Locally, as many runs
    at a time as the cores hold (`--jobs`), each in its own process."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.sweep.local import local_workers
    from taskgraph_models.training.cv import cross_validate, n_runs

    subject = fold_keys(subject, later_takes)
    names = model_names(model)
    cfg, overrides, seeds = settings.train, settings.model_overrides(), settings.seeds
    if executor is not Executor.local:
        return cv_on_executor(shards, out, names, seeds, cfg, task, subject, executor, address,
                              overrides, quiet, settings)  # fmt: skip
    store = read_store(shards)
    per_job = cfg.threads or 1
    workers = local_workers(n_runs(store, names, seeds, task, subject), per_job, jobs)
    if workers > 1:  # the grid as a local sweep: one process per run, `workers` at a time
        return cv_on_executor(shards, out, names, seeds, cfg, task, subject, executor, address,
                              overrides, quiet, settings, workers=workers,
                              cpus=per_job)  # fmt: skip
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task("cv: runs", total=n_runs(store, names, seeds, task, subject))
        label = ["cv"]
        on_step = EpochNotes(prog, bar, label, cfg.epochs)

        def on_run(m: str, s: str, seed: int, what: str) -> None:
            label[0] = f"cv {m} | held out {s} | seed {seed}"
            on_step.new_run()
            if what == "done":
                prog.update(bar, advance=1, description=f"{label[0]}: done")
            else:
                prog.note(bar, f"{label[0]}: {what}")

        df = cross_validate(
            store,
            names,
            out,
            seeds=tuple(range(seeds)),
            cfg=cfg,
            tasks=task,
            subjects=subject,
            model_overrides=overrides,
            on_run=on_run,
            on_step=on_step,
            ensemble=settings.ensemble,
            shards=shards,
            recipe=settings.recipe,
            settings=settings.to_dict(),
        )
    if not len(df):
        fail("no fold has both training and test takes")
    print_summary(out / "summary.md")
    console.print(f"tables: {out}/results.csv, results.json, summary.md; plot: {out}/results.png")


@app.command()
def baselines(
    shards: ShardsOpt,
    out: Annotated[Path | None, typer.Option(help="write results.csv/json, summary.md")] = None,
    task: Annotated[list[str] | None, typer.Option(help="restrict to task(s)")] = None,
    subject: Annotated[list[str] | None, typer.Option(help="only these held-out subjects")] = None,
    later_takes: LaterTakesOpt = None,
) -> None:
    """The trivial floors on every leave-one-subject-out fold (or the `--later-takes N`
    fold): repeat current / hold position and successor / constant velocity, scored with the
    models' metric code."""
    import pandas as pd

    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.cv import floor_rows
    from taskgraph_models.training.report import markdown, summarise, write_results

    subject = fold_keys(subject, later_takes)
    store = read_store(shards)
    df = pd.DataFrame(floor_rows(store, task, subject))
    if not len(df):
        fail("no fold has both training and test takes")
    if out is not None:
        write_results(df, out, "Trivial floors (later takes)" if later_takes
                      else "Trivial floors (LOSO test splits)")  # fmt: skip
    by_fold = df.assign(row=df["model"] + " @ " + df["subject"])
    console.print(markdown(summarise(by_fold, by="row")), soft_wrap=True, markup=False)


@app.command()
def evaluate(
    shards: ShardsOpt,
    bundle: Annotated[
        list[Path], typer.Option(help="bundle folder (e.g. RUN/final); repeat for an ensemble")
    ],
    test_subject: Annotated[
        str, typer.Option(help="the subject the bundles held out (or their fold, later:N)")
    ],
    out: Annotated[
        Path | None, typer.Option(help="write results.csv/json, summary.md, per_take.csv/md")
    ] = None,
    batch: Annotated[int, typer.Option(min=1, max=65536, help="windows per forward")] = 256,
    device: DeviceOpt = Device.auto,
    switches: Annotated[
        bool,
        typer.Option(help="also split a_{t+1} and o_{t+1} into what comes next and when "
                     "(switches.csv, switches.md)"),
    ] = False,
    motion: Annotated[
        bool,
        typer.Option(help="also split the motion error into how far and which way the predicted "
                     "displacement is off, per step and for hands and objects "
                     "(motion.csv, motion.md)"),
    ] = False,
) -> None:
    """Score trained bundles on the subject they held out, each alone and, given several (the
    seeds of one fold), as their seed ensemble (mean probabilities and motion), beside the
    fold's trivial floors; pooled over the subject's test takes and per take."""
    import pandas as pd

    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.bundle_eval import score_bundles
    from taskgraph_models.training.report import (
        markdown,
        motion_markdown,
        row_labels,
        summarise,
        switch_markdown,
        takes_under_floor_markdown,
        write_report,
        write_results,
    )

    store = read_store(shards)
    scores = score_bundles(store, bundle, test_subject, batch, device.value, switches, motion)
    df, per_take = pd.DataFrame(scores.rows), pd.DataFrame(scores.per_take)
    if out is not None:
        write_results(df, out, f"Bundles on {test_subject}", per_take=per_take)
    console.print(markdown(summarise(df.assign(row=row_labels(df)), by="row")), soft_wrap=True,
                  markup=False)  # fmt: skip
    console.print(takes_under_floor_markdown(per_take), soft_wrap=True, markup=False)
    more = ""
    reports = ((switches, scores.switches, "switches", "Next-step switches", switch_markdown),
               (motion, scores.motion, "motion", "Motion", motion_markdown))  # fmt: skip
    for asked, report_rows, stem, title, to_markdown in reports:
        if not asked:
            continue
        rep = pd.DataFrame(report_rows)
        if out is not None:
            write_report(rep, out, stem, f"{title} on {test_subject}", to_markdown)
            more += f", {stem}.csv, {stem}.md"
        console.print(to_markdown(rep), soft_wrap=True, markup=False)
    if out is not None:
        console.print(f"tables: {out}/results.csv, results.json, summary.md, per_take.csv, "
                      f"per_take.md{more}")  # fmt: skip


@app.command()
@settings_options(pass_args=True)
def train(
    out: OutOpt,
    settings_args: SettingsArgs,
    shards: Annotated[
        Path | None, typer.Option("--shards", "-s", help="graph shard folder [default: the "
                                  "--config job.json's]")
    ] = None,
    model: Annotated[
        ModelName | None, typer.Option(help="model name [default: mpnn, or the --config "
                                       "job.json's]")
    ] = None,
    test_subject: Annotated[
        str | None, typer.Option(help="hold out this subject, or test the fold later:N "
                                 "[default: none, or the --config job.json's]")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Train one model with the recipe's settings (resumes from OUT/last when present);
    selects the best validation epoch and prints the test metrics beside the fold's trivial
    floors. `--config RUN/job.json` reruns a finished run exactly."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.data import fold_normalisation, fold_split
    from taskgraph_models.training.identity import check_job, job_record, read_job
    from taskgraph_models.training.trainer import train_run

    settings, config = settings_args.resolve(), settings_args.config
    ran = read_job(config) if config is not None and config.suffix == ".json" else None
    shards = shards or (Path(ran["shards"]) if ran else None)
    if shards is None:
        fail("--shards: the graph shard folder is required (or --config RUN/job.json)")
    name = model.value if model is not None else ran["model"] if ran else "mpnn"
    if name == "all":
        fail("--model all: train takes one model; `taskgraph cv --model all` runs every one")
    if test_subject is None and ran:
        test_subject = ran["subject"] or None
    store = read_store(shards)
    tr, te = fold_split(store, test_subject)
    norm = fold_normalisation(store, test_subject, tr)
    cfg, overrides = settings.train, settings.model_overrides()
    check_job(out, job_record(store=store, shards=shards, model=name, subject=test_subject,
                              seed=cfg.seed, train=to_dict(cfg), model_overrides=overrides,
                              recipe=settings.recipe, settings=settings.to_dict(),
                              kind="train", run_dir=out))  # fmt: skip
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task(name, total=cfg.epochs)
        step_cb = EpochNotes(prog, bar, [name], cfg.epochs)

        def on_step(epoch: int, step: int, loss: float) -> None:
            prog.update(bar, completed=epoch)
            step_cb(epoch, step, loss)

        res = train_run(store, tr, te, name, out, cfg, norm, overrides, on_step=on_step)
        prog.update(bar, completed=cfg.epochs, description=f"{name}: done")  # early stops too
    if res.resumed_from is not None:
        console.print(f"resumed from epoch {res.resumed_from}")
    console.print(
        f"checkpoint: {out}/final (epoch {res.best_epoch}); curves: {out}/curves.png; "
        f"rerun: taskgraph train --config {out}/job.json --out NEW",
        soft_wrap=True,
    )
    if res.metrics:
        _print_against_floors(store, tr, te, norm, name, res.metrics)


def _print_against_floors(store, tr, te, norm, name: str, metrics: dict) -> None:
    from taskgraph_models.data import GraphWindows
    from taskgraph_models.training.floors import floor_metrics
    from taskgraph_models.training.metrics import METRICS
    from taskgraph_models.training.report import FLOOR_PREFIX, LABELS

    floors = floor_metrics(GraphWindows(store, tr, norm), GraphWindows(store, te, norm))
    table = Table(title="test metrics beside the trivial floors")
    table.add_column("row")
    for m in METRICS:
        table.add_column(LABELS[m], justify="right")
    for row, vals in {
        name: metrics,
        **{f"{FLOOR_PREFIX}{k}": v for k, v in floors.items()},
    }.items():
        table.add_row(row, *(f"{vals[m]:.3f}" for m in METRICS))
    Console(width=max(Console().width, 120)).print(table)


@app.command()
@settings_options(sections=("train",), exclude=("train.seed",), report=("seeds",))
def finetune(
    checkpoint: Annotated[Path, typer.Option(help="pretrained checkpoint folder")],
    shards: ShardsOpt,
    out: OutOpt,
    settings: Settings,
    protocol: Annotated[bool, typer.Option(help="run the Table I protocol (3 rows)")] = True,
    subject: Annotated[
        str | None,
        typer.Option(help="personalise: finetune on this subject's first --fit-takes recordings "
                     "and test on its others (the checkpoint must have held it out)"),
    ] = None,
    fit_takes: Annotated[
        int | None, typer.Option(min=1, help="with --subject: how many of its recordings finetune")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Decoder-only finetuning (encoder frozen) on a small target dataset; with --protocol the
    paper's Table I: target only / pretrained not finetuned / finetuned. With --subject and
    --fit-takes the same three rows personalise a model to a new person. The decoder is the
    checkpoint's; the training settings are the recipe's."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.finetune import TargetSplit, run_arm, table_one

    cfg, seeds = settings.train, settings.seeds
    split = TargetSplit(subject=subject, fit_takes=fit_takes)
    store = read_store(shards)
    with CommandProgress(console, quiet) as prog:
        runs = 2 * seeds if protocol else 1  # Table I: target only and finetuned, per seed
        bar = prog.add_task("finetune", total=runs * cfg.epochs)  # epochs (early stops end sooner)
        on_step = EpochNotes(prog, bar, ["finetune"], cfg.epochs, count_epochs=True)
        if protocol:
            table_one(checkpoint, store, out, cfg, seeds=tuple(range(seeds)), split=split,
                      on_step=on_step, shards=shards, recipe=settings.recipe)  # fmt: skip
        else:
            how = split.takes(store)[2]
            metrics = run_arm(checkpoint, store, "finetuned", out, replace(cfg, seed=0), split,
                              on_step, shards=shards, recipe=settings.recipe)  # fmt: skip
        prog.update(bar, completed=runs * cfg.epochs, description="finetune: done")
    if protocol:
        print_summary(out / "summary.md")
    else:
        console.print(
            f"{how}; finetuned checkpoint: {out}/final; metrics {metrics}", soft_wrap=True
        )


@app.command()
def export(
    checkpoint: Annotated[Path, typer.Option(help="checkpoint folder (e.g. RUN/final)")],
    out: OutOpt,
) -> None:
    """Write the deployable bundle the planner loads (a checkpoint without optimizer state)."""
    from taskgraph_models.bundle import Bundle

    bundle = Bundle.from_pretrained(checkpoint)  # validates version, config and shapes
    bundle.provenance["exported_from"] = str(checkpoint)
    path = bundle.save_pretrained(out)
    console.print(f"bundle: {path}")



app.command()(taskgraph_robot.promps)
app.command("robot-demos")(taskgraph_robot.robot_demos)
app.command("collect-eval")(taskgraph_robot.collect_eval)
app.command("plan-eval")(taskgraph_robot.plan_eval_cmd)
app.command()(taskgraph_sweep.sweep)
app.command()(taskgraph_reproduce.reproduce)


def main() -> None:
    app()


if __name__ == "__main__":
    main()

