"""``taskgraph``'s shared vocabulary: the console, the option types and choices every command
module uses besides the settings options (``settings_options``), and the small helpers they
share."""

from __future__ import annotations

from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import TaskID

# the error face lives in errors.py; its names stay importable from here
from bimacs_taskgraph_cli.errors import USER_ERRORS as USER_ERRORS
from bimacs_taskgraph_cli.errors import error_line as error_line
from bimacs_taskgraph_cli.errors import fail as fail
from bimacs_taskgraph_cli.progress import CommandProgress
from taskgraph_models.models import MODELS

console = Console(stderr=True)

#: --model choices: the registry's names and "all"
ModelName = Enum("ModelName", {n: n for n in (*MODELS, "all")}, type=str)


class Device(StrEnum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Policy(StrEnum):
    model = "model"
    expert = "expert"
    expert_promp = "expert_promp"


class Executor(StrEnum):
    local = "local"
    ray = "ray"


ExecutorOpt = Annotated[
    Executor, typer.Option(help="local: the jobs on this machine (--jobs at a time); ray: "
                           "jobs on Ray (pip install -e '.\\[ray]'), see docs/sweeps.md")
]
JobsOpt = Annotated[
    int | None, typer.Option(
        "--jobs", min=1, max=256, metavar="INT",
        help="local runs at once, each in its own process (default: as many as the cores "
             "hold at each run's threads, cv's --threads or 1; env TASKGRAPH_JOBS)")
]
AddressOpt = Annotated[
    str | None, typer.Option(help="Ray cluster to join (default: start one on this machine)")
]


ShardsOpt = Annotated[Path, typer.Option("--shards", "-s", help="graph shard folder")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="output folder")]
DeviceOpt = Annotated[
    Device, typer.Option(help="where to run: auto picks cuda where torch sees one, else cpu")
]


LaterTakesOpt = Annotated[
    int | None, typer.Option(min=1, help="test every person's last N recordings of each task, "
                             "fitted on their earlier ones (the fold later:N), instead of "
                             "leaving a person out")
]


def fold_keys(subject: list[str] | None, later_takes: int | None) -> list[str] | None:
    """The folds of ``--subject`` and ``--later-takes`` (at most one of them is given)."""
    if later_takes is None:
        return subject
    if subject:
        fail("--later-takes and --subject: give one (--subject later:N is the same fold)")
    from taskgraph_models.data import later_fold

    return [later_fold(later_takes)]


def model_names(chosen: list[ModelName]) -> list[str]:
    """The chosen names, every registered model for ``all``, in registry order."""
    names = [m.value for m in chosen]
    return list(MODELS) if "all" in names else list(dict.fromkeys(names))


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

