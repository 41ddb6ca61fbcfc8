"""``taskgraph``'s shared vocabulary: the console, how an error becomes one line, the option
types and choices every command module uses, and the small helpers they share."""

from __future__ import annotations

from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, NoReturn

import typer
from rich.console import Console
from rich.progress import TaskID
from rich.text import Text

from bimacs_pipeline.errors import BimacsError
from bimacs_taskgraph_cli.progress import CommandProgress
from taskgraph_models.models import MODELS
from taskgraph_models.training.metrics import METRICS
from taskgraph_models.training.trainer import TrainConfig

console = Console(stderr=True)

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


DEFAULT_TRAIN = TrainConfig()

#: --select-on choices
SELECT_ON = ("loss", "skill", *METRICS)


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
DeviceOpt = Annotated[
    Device, typer.Option(help="where to run (train, score, plan): auto picks cuda when present")
]
ValidationOpt = Annotated[
    Validation, typer.Option(help="validation split from the training subjects (model selection)")
]
RotateOpt = Annotated[
    bool,
    typer.Option(
        "--validation-rotate",
        help="nested LOSO: seed k validates on the k-th subject (mod n) of the largest training "
        "dataset, not its last, so a fold's seeds fit on different people",
    ),
]
PatienceOpt = Annotated[
    int, typer.Option(help="early stopping: epochs without validation improvement (0: never)")
]
SelectOnOpt = Annotated[
    str, typer.Option(help="what picks the best validation epoch: loss, skill (the mean skill "
                      "against the validation floors over the 7 metrics) or a metric name")
]
TranslateOpt = Annotated[
    float, typer.Option(help="augmentation: std (m) of a random scene translation per sample")
]
ScaleOpt = Annotated[
    float, typer.Option(help="augmentation: std of the log of a random scene scale per sample "
                        "(TrainConfig.scale_sigma; 0: off)", min=0.0)
]
HuberOpt = Annotated[
    float, typer.Option(help="motion loss: squared error up to this Euclidean error (m), linear "
                        "beyond (TrainConfig.motion_huber; 0: the paper's squared error)",
                        min=0.0)
]
SceneDropOpt = Annotated[
    float, typer.Option(help="decoder: per-sample probability that stages 1-2 see no scene "
                        "summary (DecoderConfig.scene_drop; 0: off)", min=0.0, max=1.0)
]
DecoderDropoutOpt = Annotated[
    float, typer.Option(help="decoder: dropout of its transformer layers (DecoderConfig."
                        "dropout)", min=0.0, max=1.0)
]


SuccessorPriorOpt = Annotated[
    bool, typer.Option(help="decoder: a_F logits start from the fit takes' successor "
                       "frequencies of the current pair (DecoderConfig.successor_prior)")
]


TimingPriorOpt = Annotated[
    bool, typer.Option(help="decoder: the horizon logits get the timing floor's rule (the "
                       "current pair until the fit takes' durations say it ended, then its "
                       "successor) with a learnt gain per step (DecoderConfig.timing_prior)")
]


def decoder_overrides(
    scene_drop: float, dropout: float, successor_prior: bool = False, timing_prior: bool = False
) -> dict | None:
    """Model overrides for the decoder options that differ from the defaults (or None)."""
    pairs = (("scene_drop", scene_drop), ("dropout", dropout), ("successor_prior", successor_prior),
             ("timing_prior", timing_prior))  # fmt: skip
    dec = {k: v for k, v in pairs if v}
    return {"decoder": dec} if dec else None


PaperOpt = Annotated[
    bool,
    typer.Option(
        "--paper-settings",
        help="the paper's literal training settings (weighted CE, beta_MSE on standardised "
        "coordinates, constant rate, last epoch) instead of the measured defaults",
    ),
]


def train_cfg(
    epochs: int,
    batch: int,
    lr: float,
    seed: int,
    max_steps: int | None,
    device: Device = Device.cpu,
    validation: Validation = Validation.auto,
    patience: int = DEFAULT_TRAIN.patience or 0,
    paper: bool = False,
    translate_m: float = DEFAULT_TRAIN.translate_m,
    select_on: str = DEFAULT_TRAIN.select_on,
    scale_sigma: float = DEFAULT_TRAIN.scale_sigma,
    motion_huber: float = DEFAULT_TRAIN.motion_huber,
    validation_rotate: bool = DEFAULT_TRAIN.validation_rotate,
) -> TrainConfig:
    common = {"epochs": epochs, "batch_size": batch, "lr": lr, "seed": seed,
              "max_steps_per_epoch": max_steps, "device": device.value}  # fmt: skip
    if select_on not in SELECT_ON:
        raise typer.BadParameter(f"--select-on {select_on!r}: one of {', '.join(SELECT_ON)}")
    if paper:
        return TrainConfig.paper(**common)
    return TrainConfig(**common, validation=validation.value, patience=patience or None,
                       translate_m=translate_m, select_on=select_on,
                       scale_sigma=scale_sigma, motion_huber=motion_huber,
                       validation_rotate=validation_rotate)  # fmt: skip


def model_names(chosen: list[ModelName]) -> list[str]:
    """The chosen names, every registered model for ``all``, in registry order."""
    names = [m.value for m in chosen]
    return list(MODELS) if "all" in names else list(dict.fromkeys(names))


def fail(message: str) -> NoReturn:
    console.print(Text.assemble(("error:", "red"), " ", message), soft_wrap=True)
    raise typer.Exit(2)


def print_summary(path: Path) -> None:
    console.print(path.read_text(), soft_wrap=True, markup=False)


class EpochNotes:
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

