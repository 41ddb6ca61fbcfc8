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
from enum import Enum, StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import click
import typer
from rich.console import Console
from rich.progress import TaskID
from rich.table import Table
from rich.text import Text
from typer.core import TyperGroup

from bimacs_pipeline.errors import BimacsError
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt
from taskgraph_models.models import MODELS
from taskgraph_models.training.trainer import TrainConfig

if TYPE_CHECKING:
    from taskgraph_models.sweep.run import SweepReport

#: --model choices: the registry's names and "all"
ModelName = Enum("ModelName", {n: n for n in (*MODELS, "all")}, type=str)

#: what a user can cause with an input: one line and exit code 2 (``--debug``: the traceback)
USER_ERRORS = (BimacsError, ValueError, KeyError, OSError, FloatingPointError)


def error_line(e: BaseException) -> str:
    """An error as one line naming the file where the error knows it."""
    if isinstance(e, OSError) and e.filename is not None:
        msg = f"{e.filename}: {e.strerror or e}"
    elif isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        msg = e.args[0]  # str(KeyError) would quote it
    else:
        msg = str(e) or type(e).__name__
    return " ".join(msg.split())


class _Commands(TyperGroup):
    """The command group: maps :data:`USER_ERRORS` of any command to :func:`_fail`."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except USER_ERRORS as e:
            if ctx.params.get("debug"):
                raise
            _fail(error_line(e))


app = typer.Typer(
    cls=_Commands,
    help="Task-graph models: training, cross-validation, finetuning, export.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True)


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help="show the traceback of an error instead of one line")
    ] = False,
) -> None:
    """Task-graph models: training, cross-validation, finetuning, export."""

_DEFAULT = TrainConfig()


class Device(StrEnum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Validation(StrEnum):
    auto = "auto"
    subject = "subject"
    take = "take"
    none = "none"


class Policy(StrEnum):
    model = "model"
    expert = "expert"
    expert_promp = "expert_promp"


class DecideOn(StrEnum):
    segment = "segment"
    step = "step"


class Executor(StrEnum):
    local = "local"
    ray = "ray"


ExecutorOpt = Annotated[
    Executor, typer.Option(help="local: one job after another here; ray: jobs in parallel on "
                           "Ray (pip install -e '.[ray]'), see docs/sweeps.md")
]
AddressOpt = Annotated[
    str | None, typer.Option(help="Ray cluster to join (default: start one on this machine)")
]


class PairRule(StrEnum):
    object_given_action = "object_given_action"
    product = "product"


ShardsOpt = Annotated[Path, typer.Option("--shards", "-s", help="graph shard folder")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="output folder")]
EpochsOpt = Annotated[
    int, typer.Option(help="epoch budget (every model gets the same; early stopping may end it)")
]
BatchOpt = Annotated[int, typer.Option(help="batch size")]
LrOpt = Annotated[float, typer.Option(help="AdamW peak learning rate")]
MaxStepsOpt = Annotated[int | None, typer.Option(help="cap steps per epoch (smoke runs)")]
DeviceOpt = Annotated[Device, typer.Option(help="where to train: auto picks cuda when present")]
ValidationOpt = Annotated[
    Validation, typer.Option(help="validation split from the training subjects (model selection)")
]
PatienceOpt = Annotated[
    int, typer.Option(help="early stopping: epochs without validation improvement (0: never)")
]
TranslateOpt = Annotated[
    float, typer.Option(help="augmentation: std (m) of a random scene translation per sample")
]
SceneDropOpt = Annotated[
    float, typer.Option(help="decoder: per-sample probability that stages 1-2 see no scene "
                        "summary (DecoderConfig.scene_drop; 0: off)", min=0.0, max=1.0)
]
DecoderDropoutOpt = Annotated[
    float, typer.Option(help="decoder: dropout of its transformer layers (DecoderConfig."
                        "dropout)", min=0.0, max=1.0)
]


def _decoder_overrides(scene_drop: float, dropout: float) -> dict | None:
    """Model overrides for the decoder options that differ from the defaults (or None)."""
    dec = {k: v for k, v in (("scene_drop", scene_drop), ("dropout", dropout)) if v}
    return {"decoder": dec} if dec else None


PaperOpt = Annotated[
    bool,
    typer.Option(
        "--paper-settings",
        help="the paper's literal training settings (weighted CE, beta_MSE on standardised "
        "coordinates, constant rate, last epoch) instead of the measured defaults",
    ),
]


def _train_cfg(
    epochs: int,
    batch: int,
    lr: float,
    seed: int,
    max_steps: int | None,
    device: Device = Device.cpu,
    validation: Validation = Validation.auto,
    patience: int = _DEFAULT.patience or 0,
    paper: bool = False,
    translate_m: float = _DEFAULT.translate_m,
) -> TrainConfig:
    common = {"epochs": epochs, "batch_size": batch, "lr": lr, "seed": seed,
              "max_steps_per_epoch": max_steps, "device": device.value}  # fmt: skip
    if paper:
        return TrainConfig.paper(**common)
    return TrainConfig(**common, validation=validation.value, patience=patience or None,
                       translate_m=translate_m)  # fmt: skip


def _models(chosen: list[ModelName]) -> list[str]:
    """The chosen names, every registered model for ``all``, in registry order."""
    names = [m.value for m in chosen]
    return list(MODELS) if "all" in names else list(dict.fromkeys(names))


def _fail(message: str) -> NoReturn:
    console.print(Text.assemble(("error:", "red"), " ", message), soft_wrap=True)
    raise typer.Exit(2)


def _print_summary(path: Path) -> None:
    console.print(path.read_text(), soft_wrap=True, markup=False)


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


class _EpochNotes:
    """An ``on_step`` callback: a note when an epoch begins (a line in the plain mode), and the
    live description shows epoch, step and loss; ``label[0]`` names the current run. With
    ``count_epochs`` the bar advances by one for every epoch begun after the first (a new run
    starting at epoch 0 counts too), for a bar whose total is the epochs of all runs."""

    def __init__(self, prog: CommandProgress, bar: TaskID, label: list[str], epochs: int,
                 count_epochs: bool = False) -> None:  # fmt: skip
        self.prog, self.bar, self.label, self.epochs = prog, bar, label, epochs
        self.count_epochs = count_epochs
        self.last: int | None = None

    def new_run(self) -> None:
        """The next step belongs to another run: its first epoch gets a note."""
        self.last = None

    def __call__(self, epoch: int, step: int, loss: float) -> None:
        where = f"{self.label[0]} [epoch {epoch + 1}/{self.epochs}"
        if epoch != self.last:
            if self.count_epochs and self.last is not None:
                self.prog.advance(self.bar)
            self.prog.note(self.bar, where + "]")
        self.last = epoch
        self.prog.update(self.bar, description=f"{where} step {step} loss {loss:.3g}]")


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
    epochs: EpochsOpt = _DEFAULT.epochs,
    batch: BatchOpt = _DEFAULT.batch_size,
    lr: LrOpt = _DEFAULT.lr,
    max_steps: MaxStepsOpt = None,
    subject: Annotated[list[str] | None, typer.Option(help="only these held-out subjects")] = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    patience: PatienceOpt = _DEFAULT.patience or 0,
    translate_m: TranslateOpt = _DEFAULT.translate_m,
    scene_drop: SceneDropOpt = 0.0,
    decoder_dropout: DecoderDropoutOpt = 0.0,
    paper_settings: PaperOpt = False,
    quiet: QuietOpt = False,
    executor: ExecutorOpt = Executor.local,
    address: AddressOpt = None,
) -> None:
    """Leave-one-subject-out cross-validation over subjects and seeds, beside the trivial
    floors of every fold; tables and a plot."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.cv import cross_validate, n_runs

    names = _models(model)
    cfg = _train_cfg(epochs, batch, lr, 0, max_steps, device, validation, patience,
                     paper_settings, translate_m)  # fmt: skip
    overrides = _decoder_overrides(scene_drop, decoder_dropout)
    if executor is not Executor.local:
        return _cv_on_executor(shards, out, names, seeds, cfg, task, subject, executor, address,
                               overrides, quiet)  # fmt: skip
    store = read_store(shards)
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task("cv: runs", total=n_runs(store, names, seeds, task, subject))
        label = ["cv"]
        on_step = _EpochNotes(prog, bar, label, cfg.epochs)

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
        )
    if not len(df):
        _fail("no fold has both training and test takes")
    _print_summary(out / "summary.md")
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
        _fail("no fold has both training and test takes")
    if out is not None:
        write_results(df, out, "Trivial floors (LOSO test splits)")
    by_fold = df.assign(row=df["model"] + " @ " + df["subject"])
    console.print(markdown(summarise(by_fold, by="row")), soft_wrap=True, markup=False)


@app.command()
def train(
    shards: ShardsOpt,
    out: OutOpt,
    model: Annotated[ModelName, typer.Option(help="model name")] = ModelName.mpnn,
    test_subject: Annotated[str | None, typer.Option(help="hold out this subject")] = None,
    epochs: EpochsOpt = _DEFAULT.epochs,
    batch: BatchOpt = _DEFAULT.batch_size,
    lr: LrOpt = _DEFAULT.lr,
    seed: Annotated[int, typer.Option(help="seed")] = 0,
    max_steps: MaxStepsOpt = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    patience: PatienceOpt = _DEFAULT.patience or 0,
    translate_m: TranslateOpt = _DEFAULT.translate_m,
    scene_drop: SceneDropOpt = 0.0,
    decoder_dropout: DecoderDropoutOpt = 0.0,
    paper_settings: PaperOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train one model (resumes from OUT/last when present); selects the best validation
    epoch and prints the test metrics beside the fold's trivial floors."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.data import loso_takes
    from taskgraph_models.training.trainer import train_run

    (name,) = _models([model])
    store = read_store(shards)
    tr, te = loso_takes(store, test_subject)
    norm = (
        store.meta.normalisation["folds"][test_subject]
        if test_subject
        else store.meta.normalisation["all"]
    )
    cfg = _train_cfg(epochs, batch, lr, seed, max_steps, device, validation, patience,
                     paper_settings, translate_m)  # fmt: skip
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task(name, total=cfg.epochs)
        step_cb = _EpochNotes(prog, bar, [name], cfg.epochs)

        def on_step(epoch: int, step: int, loss: float) -> None:
            prog.update(bar, completed=epoch)
            step_cb(epoch, step, loss)

        res = train_run(store, tr, te, name, out, cfg, norm,
                        _decoder_overrides(scene_drop, decoder_dropout), on_step=on_step)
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
    epochs: EpochsOpt = _DEFAULT.epochs,
    batch: BatchOpt = _DEFAULT.batch_size,
    lr: LrOpt = _DEFAULT.lr,
    seeds: Annotated[int, typer.Option(help="seeds")] = 1,
    max_steps: MaxStepsOpt = None,
    device: DeviceOpt = Device.cpu,
    validation: ValidationOpt = Validation.auto,
    patience: PatienceOpt = _DEFAULT.patience or 0,
    quiet: QuietOpt = False,
) -> None:
    """Decoder-only finetuning (encoder frozen) on a small target dataset; with --protocol the
    paper's Table I: target only / pretrained not finetuned / finetuned."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.training.finetune import finetune as run_finetune
    from taskgraph_models.training.finetune import table_one, target_split

    cfg = _train_cfg(epochs, batch, lr, 0, max_steps, device, validation, patience)
    store = read_store(shards)
    with CommandProgress(console, quiet) as prog:
        runs = 2 * seeds if protocol else 1  # Table I: target only and finetuned, per seed
        bar = prog.add_task("finetune", total=runs * cfg.epochs)  # epochs (early stops end sooner)
        on_step = _EpochNotes(prog, bar, ["finetune"], cfg.epochs, count_epochs=True)
        if protocol:
            table_one(checkpoint, store, out, cfg, seeds=tuple(range(seeds)), on_step=on_step)
        else:
            tr, te, how = target_split(store)
            res = run_finetune(checkpoint, store, tr, te, out, replace(cfg, seed=0),
                               on_step=on_step)  # fmt: skip
        prog.update(bar, completed=runs * cfg.epochs, description="finetune: done")
    if protocol:
        _print_summary(out / "summary.md")
    else:
        console.print(
            f"{how}; finetuned checkpoint: {out}/final; metrics {res.metrics}", soft_wrap=True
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


@app.command()
def promps(
    out: OutOpt,
    task: Annotated[
        str, typer.Option(help="tasks whose robot demos to learn from")
    ] = "cooking,clear_up",
    demos: Annotated[int, typer.Option(help="robot demonstrations per task")] = 15,
    seed: Annotated[int, typer.Option(help="seed")] = 0,
    quiet: QuietOpt = False,
) -> None:
    """Learn the ProMP library (one per action) from scripted robot demos in the simulation."""
    from taskgraph_models.planning.evaluate import build_library

    tasks = [t.strip() for t in task.split(",")]
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task("promps: robot demonstrations", total=len(tasks) * demos)
        lib = build_library(tasks, demos, seed, on_demo=lambda t: prog.update(
            bar, advance=1, description=f"promps: {t} demonstrations"))  # fmt: skip
    path = lib.save(out if out.suffix == ".json" else out / "promps.json")
    console.print(f"{len(lib)} ProMPs ({', '.join(lib.actions())}) -> {path}")


@app.command("robot-demos")
def robot_demos(
    out: OutOpt,
    task: Annotated[str, typer.Option(help="tasks")] = "cooking,clear_up",
    n: Annotated[int, typer.Option(help="demonstrations per task")] = 15,
    seed: Annotated[int, typer.Option(help="seed")] = 0,
) -> None:
    """Scripted robot demonstrations in the simulation, written in the KIT release format
    (ingest them with `bimacs ingest OUT --out DATASET --name robot` for finetuning)."""
    import numpy as np

    from tabletop_sim import robot_demonstrations, write_release

    rng = np.random.default_rng(seed)
    recs = [r for t in task.split(",") for r in robot_demonstrations(t.strip(), n, rng)]
    for p in write_release(recs, out):
        console.print(str(p))


@app.command("collect-eval")
def collect_eval(
    root: Annotated[Path, typer.Argument(help="folder holding plan-eval outputs (trials.csv)")],
) -> None:
    """Gather every trials.csv below ROOT into ROOT/table2.md and ROOT/table2.csv."""
    import pandas as pd

    from bimacs_pipeline.io import atomic_write_bytes
    from taskgraph_models.planning.evaluate import table_two

    files = sorted(root.rglob("trials.csv"))
    if not files:
        _fail(f"no trials.csv below {root}")
    tables = []
    for f in files:
        try:
            tables.append(pd.read_csv(f))
        except (ValueError, pd.errors.ParserError) as e:  # also empty or not UTF-8
            _fail(f"{f}: not a readable trials table: {error_line(e)}")
    df = pd.concat(tables, ignore_index=True)
    try:
        md = table_two(df)
    except KeyError as e:
        _fail(f"{root}: a trials.csv below lacks the column {e}; rerun plan-eval")
    atomic_write_bytes(root / "table2.csv", df.to_csv(index=False).encode())
    atomic_write_bytes(root / "table2.md", md.encode())
    _print_summary(root / "table2.md")


@app.command("plan-eval")
def plan_eval_cmd(
    out: OutOpt,
    checkpoint: Annotated[Path | None, typer.Option(help="bundle from `taskgraph export`")] = None,
    task: Annotated[str, typer.Option(help="cooking or clear_up")] = "clear_up",
    trials: Annotated[int, typer.Option(help="trials")] = 10,
    library: Annotated[Path | None, typer.Option(help="ProMP library (default: learn one)")] = None,
    policy: Annotated[
        Policy, typer.Option(help="model (the planner) or an expert reference")
    ] = Policy.model,
    k: Annotated[int, typer.Option(help="top-k candidates")] = 4,
    seed: Annotated[int, typer.Option(help="seed of the scenes")] = 0,
    max_seconds: Annotated[float, typer.Option(help="trial time limit (simulated s)")] = 60.0,
    decide_on: Annotated[
        DecideOn, typer.Option(help="pair probabilities: next segment (a_F, o_F) or next step")
    ] = DecideOn.segment,
    rollout_sigma_m: Annotated[
        float | None,
        typer.Option(help="rollout error std (m) in the ProMP distance [default: the bundle's "
                     "validation motion RMSE]"),
    ] = None,
    pair_rule: Annotated[
        PairRule, typer.Option(help="mask and p(a) p(o): product, or p(a) p(o | feasible for a)")
    ] = PairRule.product,
    break_idle_deadlock: Annotated[
        bool, typer.Option(help="never both hands idle at once (the paper's planner: off)")
    ] = True,
    motion_weight: Annotated[
        float, typer.Option(help="score = p x motion score ** w (1: the paper's product)")
    ] = 1.0,
    device: DeviceOpt = Device.cpu,
    quiet: QuietOpt = False,
) -> None:
    """Planner trials in the simulated tabletop: Table II (success, infeasibility, RMSE)."""
    from taskgraph_models.bundle import Bundle
    from taskgraph_models.planning.evaluate import build_library, plan_eval
    from taskgraph_models.planning.library import ProMPLibrary
    from taskgraph_models.planning.planner import PlannerConfig

    policy = policy.value
    lib = ProMPLibrary.load(library) if library else build_library(["cooking", "clear_up"], 15)
    bundle = None
    if policy == "model":
        if checkpoint is None:
            raise typer.BadParameter("--checkpoint is required with --policy model")
        bundle = Bundle.from_pretrained(checkpoint)
    cfg = PlannerConfig(k=k, decide_on=decide_on.value, rollout_sigma_m=rollout_sigma_m,
                        pair_rule=pair_rule.value, device=device.value,
                        break_idle_deadlock=break_idle_deadlock,
                        motion_weight=motion_weight)  # fmt: skip
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task(f"plan-eval {task}: trials", total=trials)
        plan_eval(task, trials, lib, out, bundle, cfg=cfg, seed=seed, policy=policy,
                  max_seconds=max_seconds, on_trial=lambda i, r: prog.advance(bar))  # fmt: skip
    _print_summary(out / "summary.md")
    console.print(f"trials: {out}/trials.csv; one trial: {out}/trial0.png")


def _cv_on_executor(shards: Path, out: Path, names: list[str], seeds: int, cfg: TrainConfig,
                    task: list[str] | None, subject: list[str] | None, executor: Executor,
                    address: str | None, overrides: dict | None = None,
                    quiet: bool = False) -> None:  # fmt: skip
    """``taskgraph cv --executor ray``: the same grid as one sweep; the tables where cv puts
    them. Like cv it always resumes (finished runs are skipped)."""
    from taskgraph_models.sweep.jobs import cv_sweep
    from taskgraph_models.sweep.monitor import Monitor
    from taskgraph_models.sweep.run import run_sweep

    plan = cv_sweep(shards, out, names, range(seeds), cfg, task, subject, overrides,
                    gpus=1.0 if cfg.device == "cuda" else 0.0)  # fmt: skip
    monitor = Monitor([j.id for j in plan.jobs], console, quiet=quiet)
    report = run_sweep(plan, executor.value, resume=True, address=address, monitor=monitor)
    _report_sweep(report, out, [out])


def _report_sweep(report: SweepReport, out: Path, tables: list[Path]) -> None:
    for folder in tables:
        if (folder / "summary.md").exists():
            _print_summary(folder / "summary.md")
    console.print(f"jobs: {out}/jobs.md, {out}/jobs.csv", soft_wrap=True)
    if report.failed:
        console.print(f"{len(report.failed)} job(s) failed: {', '.join(report.failed)}; "
                      "rerun with --resume to retry them", soft_wrap=True)  # fmt: skip
        raise typer.Exit(1)


@app.command()
def sweep(
    config: Annotated[Path, typer.Argument(help="sweep config (.toml, .yaml); see configs/")],
    executor: ExecutorOpt = Executor.local,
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
    live table of its jobs; every experiment's tables as `taskgraph cv` writes them. Exit code
    1 when a job failed for good (it is listed, with its error, in OUT/jobs.md)."""
    from taskgraph_models.sweep.config import load_config
    from taskgraph_models.sweep.jobs import plan_sweep
    from taskgraph_models.sweep.monitor import Monitor
    from taskgraph_models.sweep.run import run_sweep

    plan = plan_sweep(load_config(config), config, out)
    console.print(f"{len(plan.jobs)} jobs in {len(plan.experiments)} experiment(s) -> {plan.out}",
                  soft_wrap=True)  # fmt: skip
    monitor = Monitor([j.id for j in plan.jobs], console, quiet=quiet)
    report = run_sweep(plan, executor.value, resume=resume, address=address, monitor=monitor)
    _report_sweep(report, plan.out, [e.out for e in plan.experiments])


def main() -> None:
    app()


if __name__ == "__main__":
    main()
