"""``taskgraph``: the model zoo's command line.

Every command reports the toolkit's errors the same way (:class:`_Commands`): the project's own
(``BimacsError`` and its subclasses: ``BundleError``, ``TrainingDivergedError``, the pipeline's),
an unusable input (``ValueError``, e.g. a pydantic validation error, a corrupt Parquet or CSV
file) and a path the user gave that cannot be read (``OSError``) become one line
``error: <file>: <problem>`` on stderr and exit code 2; ``taskgraph --debug <command>`` shows the
traceback instead. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from bimacs_taskgraph_cli import taskgraph_robot, taskgraph_sweep
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt
from bimacs_taskgraph_cli.taskgraph_options import (
    DEFAULT_TRAIN,
    USER_ERRORS,
    AddressOpt,
    BatchOpt,
    DecoderDropoutOpt,
    Device,
    DeviceOpt,
    EpochNotes,
    EpochsOpt,
    Executor,
    ExecutorOpt,
    HuberOpt,
    LrOpt,
    MaxStepsOpt,
    ModelName,
    OutOpt,
    PaperOpt,
    PatienceOpt,
    RotateOpt,
    ScaleOpt,
    SceneDropOpt,
    SelectOnOpt,
    ShardsOpt,
    SuccessorPriorOpt,
    TimingPriorOpt,
    TranslateOpt,
    Validation,
    ValidationOpt,
    console,
    decoder_overrides,
    error_line,
    fail,
    model_names,
    print_summary,
    train_cfg,
)
from bimacs_taskgraph_cli.taskgraph_sweep import cv_on_executor


class _Commands(TyperGroup):
    """The command group: maps :data:`USER_ERRORS` of any command to :func:`fail`."""

    def invoke(self, ctx: typer.Context) -> Any:
        try:
            return super().invoke(ctx)
        except USER_ERRORS as e:
            if ctx.params.get("debug"):
                raise
            fail(error_line(e))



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
def cv(
    shards: ShardsOpt,
    out: OutOpt,
    model: Annotated[
        list[ModelName], typer.Option(help="model(s); repeat the option, or 'all'")
    ] = [ModelName.mpnn],  # noqa: B006
    task: Annotated[
        list[str] | None, typer.Option(help="restrict to task(s) (single-task)")
    ] = None,
    seeds: Annotated[int, typer.Option(help="seeds per fold")] = 4,
    epochs: EpochsOpt = DEFAULT_TRAIN.epochs,
    batch: BatchOpt = DEFAULT_TRAIN.batch_size,
    lr: LrOpt = DEFAULT_TRAIN.lr,
    max_steps: MaxStepsOpt = None,
    subject: Annotated[list[str] | None, typer.Option(help="only these held-out subjects")] = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    validation_rotate: RotateOpt = False,
    patience: PatienceOpt = DEFAULT_TRAIN.patience or 0,
    translate_m: TranslateOpt = DEFAULT_TRAIN.translate_m,
    scale_sigma: ScaleOpt = DEFAULT_TRAIN.scale_sigma,
    motion_huber: HuberOpt = DEFAULT_TRAIN.motion_huber,
    select_on: SelectOnOpt = DEFAULT_TRAIN.select_on,
    scene_drop: SceneDropOpt = 0.0,
    decoder_dropout: DecoderDropoutOpt = 0.0,
    successor_prior: SuccessorPriorOpt = False,
    timing_prior: TimingPriorOpt = False,
    paper_settings: PaperOpt = False,
    ensemble: Annotated[
        bool, typer.Option(help="also score each fold's seed ensemble (rows <model>:ensemble)")
    ] = False,
    quiet: QuietOpt = False,
    executor: ExecutorOpt = Executor.local,
    address: AddressOpt = None,
) -> None:
    """Leave-one-subject-out cross-validation over subjects and seeds, beside the trivial
    floors of every fold; tables and a plot."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.cv import cross_validate, n_runs

    names = model_names(model)
    cfg = train_cfg(epochs, batch, lr, 0, max_steps, device, validation, patience,
                     paper_settings, translate_m, select_on, scale_sigma, motion_huber,
                     validation_rotate)  # fmt: skip
    overrides = decoder_overrides(scene_drop, decoder_dropout, successor_prior, timing_prior)
    if executor is not Executor.local:
        if ensemble:
            fail("--ensemble runs with the local executor; score a sweep's seeds with "
                 "`taskgraph evaluate --bundle RUN/final ...`")  # fmt: skip
        return cv_on_executor(shards, out, names, seeds, cfg, task, subject, executor, address,
                               overrides, quiet)  # fmt: skip
    store = read_store(shards)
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
            ensemble=ensemble,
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
) -> None:
    """The trivial floors on every leave-one-subject-out fold: repeat current / hold position
    and successor / constant velocity, scored with the models' metric code."""
    import pandas as pd

    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.cv import floor_rows
    from taskgraph_models.training.report import markdown, summarise, write_results

    store = read_store(shards)
    df = pd.DataFrame(floor_rows(store, task, subject))
    if not len(df):
        fail("no fold has both training and test takes")
    if out is not None:
        write_results(df, out, "Trivial floors (LOSO test splits)")
    by_fold = df.assign(row=df["model"] + " @ " + df["subject"])
    console.print(markdown(summarise(by_fold, by="row")), soft_wrap=True, markup=False)


@app.command()
def evaluate(
    shards: ShardsOpt,
    bundle: Annotated[
        list[Path], typer.Option(help="bundle folder (e.g. RUN/final); repeat for an ensemble")
    ],
    test_subject: Annotated[str, typer.Option(help="the subject the bundles held out")],
    out: Annotated[Path | None, typer.Option(help="write results.csv/json, summary.md")] = None,
    batch: BatchOpt = 256,
    device: DeviceOpt = Device.cpu,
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
    fold's trivial floors."""
    import pandas as pd

    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.bundle_eval import score_bundles
    from taskgraph_models.training.report import (
        markdown,
        motion_markdown,
        row_labels,
        summarise,
        switch_markdown,
        write_report,
        write_results,
    )

    store = read_store(shards)
    scores = score_bundles(store, bundle, test_subject, batch, device.value, switches, motion)
    df = pd.DataFrame(scores.rows)
    if out is not None:
        write_results(df, out, f"Bundles on {test_subject}")
    console.print(markdown(summarise(df.assign(row=row_labels(df)), by="row")), soft_wrap=True,
                  markup=False)  # fmt: skip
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
        console.print(f"tables: {out}/results.csv, results.json, summary.md{more}")


@app.command()
def train(
    shards: ShardsOpt,
    out: OutOpt,
    model: Annotated[ModelName, typer.Option(help="model name")] = ModelName.mpnn,
    test_subject: Annotated[str | None, typer.Option(help="hold out this subject")] = None,
    epochs: EpochsOpt = DEFAULT_TRAIN.epochs,
    batch: BatchOpt = DEFAULT_TRAIN.batch_size,
    lr: LrOpt = DEFAULT_TRAIN.lr,
    seed: Annotated[int, typer.Option(help="seed")] = 0,
    max_steps: MaxStepsOpt = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    validation_rotate: RotateOpt = False,
    patience: PatienceOpt = DEFAULT_TRAIN.patience or 0,
    translate_m: TranslateOpt = DEFAULT_TRAIN.translate_m,
    scale_sigma: ScaleOpt = DEFAULT_TRAIN.scale_sigma,
    motion_huber: HuberOpt = DEFAULT_TRAIN.motion_huber,
    select_on: SelectOnOpt = DEFAULT_TRAIN.select_on,
    scene_drop: SceneDropOpt = 0.0,
    decoder_dropout: DecoderDropoutOpt = 0.0,
    successor_prior: SuccessorPriorOpt = False,
    timing_prior: TimingPriorOpt = False,
    paper_settings: PaperOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train one model (resumes from OUT/last when present); selects the best validation
    epoch and prints the test metrics beside the fold's trivial floors."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.data import loso_takes
    from taskgraph_models.training.trainer import train_run

    (name,) = model_names([model])
    store = read_store(shards)
    tr, te = loso_takes(store, test_subject)
    norm = (
        store.meta.normalisation["folds"][test_subject]
        if test_subject
        else store.meta.normalisation["all"]
    )
    cfg = train_cfg(epochs, batch, lr, seed, max_steps, device, validation, patience,
                     paper_settings, translate_m, select_on, scale_sigma, motion_huber,
                     validation_rotate)  # fmt: skip
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task(name, total=cfg.epochs)
        step_cb = EpochNotes(prog, bar, [name], cfg.epochs)

        def on_step(epoch: int, step: int, loss: float) -> None:
            prog.update(bar, completed=epoch)
            step_cb(epoch, step, loss)

        res = train_run(store, tr, te, name, out, cfg, norm,
                        decoder_overrides(scene_drop, decoder_dropout, successor_prior,
                                          timing_prior),
                        on_step=on_step)
        prog.update(bar, completed=cfg.epochs, description=f"{name}: done")  # early stops too
    if res.resumed_from is not None:
        console.print(f"resumed from epoch {res.resumed_from}")
    console.print(
        f"checkpoint: {out}/final (epoch {res.best_epoch}); curves: {out}/curves.png",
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
def finetune(
    checkpoint: Annotated[Path, typer.Option(help="pretrained checkpoint folder")],
    shards: ShardsOpt,
    out: OutOpt,
    protocol: Annotated[bool, typer.Option(help="run the Table I protocol (3 rows)")] = True,
    epochs: EpochsOpt = DEFAULT_TRAIN.epochs,
    batch: BatchOpt = DEFAULT_TRAIN.batch_size,
    lr: LrOpt = DEFAULT_TRAIN.lr,
    seeds: Annotated[int, typer.Option(help="seeds")] = 1,
    max_steps: MaxStepsOpt = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    validation_rotate: RotateOpt = False,
    patience: PatienceOpt = DEFAULT_TRAIN.patience or 0,
    select_on: SelectOnOpt = DEFAULT_TRAIN.select_on,
    subject: Annotated[
        str | None,
        typer.Option(help="personalise: finetune on this subject's first --fit-takes recordings "
                     "and test on its others (the checkpoint must have held it out)"),
    ] = None,
    fit_takes: Annotated[
        int | None, typer.Option(help="with --subject: how many of its recordings finetune")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Decoder-only finetuning (encoder frozen) on a small target dataset; with --protocol the
    paper's Table I: target only / pretrained not finetuned / finetuned. With --subject and
    --fit-takes the same three rows personalise a model to a new person."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.finetune import TargetSplit, run_arm, table_one

    cfg = train_cfg(epochs, batch, lr, 0, max_steps, device, validation, patience,
                    select_on=select_on, validation_rotate=validation_rotate)  # fmt: skip
    split = TargetSplit(subject=subject, fit_takes=fit_takes)
    store = read_store(shards)
    with CommandProgress(console, quiet) as prog:
        runs = 2 * seeds if protocol else 1  # Table I: target only and finetuned, per seed
        bar = prog.add_task("finetune", total=runs * cfg.epochs)  # epochs (early stops end sooner)
        on_step = EpochNotes(prog, bar, ["finetune"], cfg.epochs, count_epochs=True)
        if protocol:
            table_one(checkpoint, store, out, cfg, seeds=tuple(range(seeds)), split=split,
                      on_step=on_step)  # fmt: skip
        else:
            how = split.takes(store)[2]
            metrics = run_arm(checkpoint, store, "finetuned", out, replace(cfg, seed=0), split,
                              on_step)  # fmt: skip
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()

