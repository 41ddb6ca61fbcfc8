"""Progress of the long commands, one helper for both command lines.

Three modes, picked once per command by :class:`CommandProgress`:

* ``live``: stderr is a terminal: a rich bar per task with its description, the count done of
  the total, the elapsed time and the estimated time left;
* ``plain``: stderr is not a terminal (a log file, a pipe, CI): one line per change of a count,
  ``<description>: <done>/<total> [<elapsed> elapsed, ~<left> left]``, and the lines of
  :meth:`CommandProgress.note`; never a bar's control characters or its last frame;
* ``quiet`` (``--quiet``): nothing. Results, warnings and errors still print; only the progress
  is silenced.

Callers update counts (``update``/``advance``) as often as they like: a description change alone
prints nothing in the plain mode, so per-step updates (an epoch's loss) do not flood a log;
:meth:`note` is for the few events worth a line there (a run starts, a new epoch).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

Mode = Literal["live", "plain", "quiet"]
#: a line of the plain mode (what log readers and the tests can match)
PLAIN_LINE = re.compile(
    r"^(?P<what>.+): (?P<done>\d+)(?:/(?P<total>\d+))? \[\d+:\d\d:\d\d elapsed", re.M
)
#: the ``--quiet`` option of every command that shows progress
QuietOpt = Annotated[
    bool, typer.Option("--quiet", "-q", help="no progress output (results and errors still print)")
]


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


@dataclass
class _Plain:
    """A task of the plain mode: what its last line said."""

    description: str
    total: int | None
    completed: int = 0
    started: float = field(default_factory=time.monotonic)


class CommandProgress:
    """A context manager with rich's task API (``add_task``, ``update``, ``advance``) in the
    mode of the module docstring; ``quiet`` wins, else a terminal gets the live bar."""

    def __init__(self, console: Console, quiet: bool = False) -> None:
        self.console = console
        self.mode: Mode = "quiet" if quiet else ("live" if console.is_terminal else "plain")
        self._live = (
            Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=console,
            )
            if self.mode == "live"
            else None
        )
        self._plain: dict[int, _Plain] = {}

    def __enter__(self) -> CommandProgress:
        if self._live is not None:
            self._live.__enter__()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._live is not None:
            self._live.__exit__(exc_type, exc, tb)

    def add_task(self, description: str, total: int | None = None) -> TaskID:
        if self._live is not None:
            return self._live.add_task(description, total=total)
        k = TaskID(len(self._plain))
        self._plain[k] = _Plain(description, total)
        return k

    def update(
        self,
        task: TaskID,
        *,
        total: int | None = None,
        completed: int | None = None,
        advance: int = 0,
        description: str | None = None,
    ) -> None:
        if self._live is not None:
            self._live.update(task, total=total, completed=completed, advance=advance or None,
                              description=description)  # fmt: skip
            return
        if self.mode == "quiet":
            return
        t = self._plain[task]
        t.total = total if total is not None else t.total
        t.description = description if description is not None else t.description
        done = (completed if completed is not None else t.completed) + advance
        if done != t.completed:
            t.completed = done
            self.console.print(self._line(t), soft_wrap=True, markup=False, highlight=False)

    def advance(self, task: TaskID, advance: int = 1) -> None:
        self.update(task, advance=advance)

    def note(self, task: TaskID, text: str) -> None:
        """An event: the live bar shows it as its description, the plain mode prints it."""
        if self._live is not None:
            self._live.update(task, description=text)
        elif self.mode == "plain":
            t = self._plain[task]
            t.description = text
            self.console.print(text, soft_wrap=True, markup=False, highlight=False)

    @staticmethod
    def _line(t: _Plain) -> str:
        elapsed = time.monotonic() - t.started
        if t.total is None:
            return f"{t.description}: {t.completed} [{_clock(elapsed)} elapsed]"
        left = elapsed / t.completed * (t.total - t.completed) if t.completed > 0 else None
        eta = f", ~{_clock(left)} left" if left is not None and t.completed < t.total else ""
        return f"{t.description}: {t.completed}/{t.total} [{_clock(elapsed)} elapsed{eta}]"
