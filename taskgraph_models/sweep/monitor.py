"""What a sweep shows while it runs: a live table of its jobs, or plain lines for a log.

Executors report events (:meth:`Monitor.event`): a job is ``queued``, ``running``, reports an
``epoch``, is ``retrying`` after a failure, ``done`` or ``failed`` (for good), or ``skipped``
(finished before this run). On a terminal the table redraws in place (rich ``Live``) with the
state, epoch, latest validation loss, retries and time of every job and a footer with the
counts and an ETA; when stderr is not a terminal each state change is one line in the form of
the commands' plain progress (``cli/progress.py``: ``sweep <job> <state>: <finished>/<jobs>
[0:01:02 elapsed, ~0:03:00 left]``), so a log file
or SLURM's output holds a readable history instead of redraw codes; ``quiet`` (the commands'
``--quiet``) shows neither (results and errors still print).

ETA: the mean time of the jobs finished in this run, times the jobs left, divided by how many
run at once (the most seen running together); none until a job has finished.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

STATES = ("queued", "running", "retrying", "done", "skipped", "failed")
_STYLE = {"running": "cyan", "retrying": "yellow", "done": "green", "skipped": "dim",
          "failed": "red", "queued": ""}  # fmt: skip


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


@dataclass
class JobStatus:
    state: str = "queued"
    epoch: int | None = None
    val_loss: float | None = None
    retries: int = 0
    error: str = ""
    started: float | None = None
    seconds: float | None = None
    info: dict[str, Any] = field(default_factory=dict)  # last epoch report (pid, node)


class Monitor:
    """Collects job events; renders them live or as lines. Thread-safe (Ray's callbacks and the
    local executor call it from the driver)."""

    def __init__(self, job_ids: list[str], console: Console | None = None,
                 live: bool | None = None,
                 hook: Callable[[str, str, dict], None] | None = None,
                 quiet: bool = False) -> None:  # fmt: skip
        self.console = console or Console(stderr=True)
        self.jobs = {j: JobStatus() for j in job_ids}
        self.live = self.console.is_terminal if live is None else live
        self.quiet = quiet
        if quiet:
            self.live = False
        self.hook = hook  # tests: act on an event (e.g. kill a worker)
        self._lock = threading.Lock()
        self._live: Live | None = None
        self._t0 = time.monotonic()
        self._most_running = 1

    def __enter__(self) -> Monitor:
        if self.live:
            self._live = Live(self.table(), console=self.console, refresh_per_second=2,
                              transient=False)  # fmt: skip
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.update(self.table())
            self._live.__exit__(*exc)
            self._live = None

    def event(self, job: str, what: str, info: dict | None = None) -> None:
        info = info or {}
        with self._lock:
            s = self.jobs.setdefault(job, JobStatus())
            now = time.monotonic()
            line = None
            if what == "epoch":
                s.epoch = info.get("epoch", s.epoch)
                s.val_loss = info.get("val_loss", s.val_loss)
                s.info = info
                if s.state != "running":
                    s.state = "running"
            else:
                if what == "running" and s.started is None:
                    s.started = now
                if what == "retrying":
                    s.retries += 1
                    s.error = info.get("error", "")
                if what in ("done", "failed") and s.started is not None:
                    s.seconds = now - s.started
                if what == "failed":
                    s.error = info.get("error", s.error)
                s.state = what
                line = f"sweep {job} {what}" + (f" ({s.error})" if what in ("retrying", "failed")
                                                 else "")  # fmt: skip
            running = sum(1 for x in self.jobs.values() if x.state == "running")
            self._most_running = max(self._most_running, running)
        if self.hook:
            self.hook(job, what, info)
        if self._live is not None:
            self._live.update(self.table())
        elif line is not None and not self.quiet:
            c = self.counts()
            ended = c["done"] + c["skipped"] + c["failed"]
            eta = self.eta_s()
            left = f", ~{_clock(eta)} left" if eta is not None else ""
            line += f": {ended}/{len(self.jobs)} [{_clock(now - self._t0)} elapsed{left}]"
            self.console.print(line, soft_wrap=True, markup=False, highlight=False)

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for s in self.jobs.values():
            out[s.state] += 1
        return out

    def eta_s(self) -> float | None:
        took = [s.seconds for s in self.jobs.values() if s.state == "done" and s.seconds]
        left = sum(1 for s in self.jobs.values() if s.state in ("queued", "running", "retrying"))
        if not took:
            return None
        return sum(took) / len(took) * left / self._most_running

    def table(self) -> Table:
        c = self.counts()
        eta = self.eta_s()
        caption = " ".join(f"{k} {v}" for k, v in c.items() if v) + (
            f" | ETA {eta / 60:.1f} min" if eta is not None else "") + (
            f" | {(time.monotonic() - self._t0) / 60:.1f} min elapsed")  # fmt: skip
        t = Table(title="sweep", caption=caption)
        for col in ("job", "state", "epoch", "val loss", "retries", "time (s)", "error"):
            right = col in ("epoch", "retries", "time (s)")
            t.add_column(col, justify="right" if right else "left")
        now = time.monotonic()
        for job, s in self.jobs.items():
            secs = s.seconds if s.seconds is not None else (
                now - s.started if s.started is not None and s.state == "running" else None)
            t.add_row(job, f"[{_STYLE[s.state]}]{s.state}[/]" if _STYLE[s.state] else s.state,
                      "" if s.epoch is None else str(s.epoch),
                      "" if s.val_loss is None else f"{s.val_loss:.4g}",
                      str(s.retries) if s.retries else "",
                      "" if secs is None else f"{secs:.0f}", s.error[:60])  # fmt: skip
        return t
