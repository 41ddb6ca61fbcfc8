"""``taskgraph reproduce CONFIG``: one reported table regenerated end to end, from the data to
a Markdown table and a figure (registered on the app in :mod:`bimacs_taskgraph_cli.taskgraph`).

A reproduce config (``configs/reproduce/*.toml``, format in ``docs/reproduce.md``) lists the
toolkit's command lines (``bimacs ...``, ``taskgraph ...``, ``python benchmarks/X.py ...``) as
``[[step]]`` tables, each run as a subprocess of this interpreter in the repository root, its
output in ``OUT/logs/``; and a ``[publish]`` table naming the Markdown table and the figure the
steps produce. Every command of the toolkit skips finished work or resumes, so a rerun after an
interruption continues where the last one stopped. At the end the table is written with a
provenance block (date, machine, commit, the command, wall times) into ``OUT/published/`` and,
for a full run, into ``docs/results/``. ``--smoke`` runs each step's small form into its own
folder and never publishes: it checks that the pipeline runs.
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, BinaryIO, Literal

import pydantic
import typer
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from bimacs_pipeline.config_io import dotted, toml_lines
from bimacs_pipeline.errors import BimacsError
from bimacs_taskgraph_cli.errors import console, fail
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt

#: the repository root (the command line is installed editable from it): the steps run here
REPO = Path(__file__).resolve().parents[1]
#: where a full run publishes unless --publish-to says otherwise
PUBLISH_ROOT = REPO / "docs" / "results"
#: the placeholders every config has; its ``[vars]`` add more
BUILTINS = ("out", "repo", "shared")
#: the programs a step may run, and how: the toolkit's entry points through this interpreter
PROGRAMS: dict[str, list[str]] = {
    "bimacs": [sys.executable, "-m", "bimacs_taskgraph_cli.bimacs"],
    "taskgraph": [sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph"],
    "python": [sys.executable],
}
#: the file in a work folder that says which config and form wrote it
MARKER = ".reproduce.json"
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")
_GLOB = re.compile(r"[*?\[]")
_PATH = re.compile(r"\{[A-Za-z_][A-Za-z0-9_]*\}")  # an argument that starts with one: a path


class ReproduceConfigError(BimacsError, ValueError):
    """A reproduce config that cannot be read or does not validate (the message names the file,
    the line and the key)."""


# --- the config ------------------------------------------------------------------------------


def _text(v: Any) -> Any:
    """A TOML number where a string is expected (``epochs = 8``, ``["--seeds", 2]``) as its text."""
    return str(v) if isinstance(v, int | float) and not isinstance(v, bool) else v


#: an argument or a variable's value: a string (a TOML number is taken as its text)
Text = Annotated[str, BeforeValidator(_text)]
Value = Text | list[Text]


class Step(BaseModel):
    """One command line of the toolkit (``run``), with its ``--smoke`` form."""

    model_config = ConfigDict(extra="forbid")
    #: what the progress, the logs and the provenance call it (default: the program and the
    #: subcommand, e.g. "taskgraph cv"); may hold the ``each`` placeholders
    name: str | None = None
    #: the argument list; the first is bimacs, taskgraph or python
    run: list[Text] = Field(min_length=1)
    #: the whole argument list of the --smoke form (default: ``run``)
    smoke: list[Text] | None = Field(None, min_length=1)
    #: arguments appended to the --smoke form (after ``smoke`` or ``run``)
    smoke_args: list[Text] = []
    #: run in one form only (default: both)
    only: Literal["full", "smoke"] | None = None
    #: list variables to repeat the step over, one run per combination (in the order given)
    each: list[str] = []
    #: a file for the step's standard output (default: its log, with the standard error)
    stdout: str | None = None

    @model_validator(mode="after")
    def _smoke_keys(self) -> Step:
        if self.only == "full" and (self.smoke is not None or self.smoke_args):
            raise ValueError('only = "full": the step has no --smoke form to give smoke keys to')
        return self


class Publish(BaseModel):
    """What a run publishes: ``<root>/<name>.md`` (the table with its provenance) and
    ``<root>/<name>.png`` (the figure)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    #: the Markdown table the steps produce (copied below the provenance block)
    table: str = Field(pattern=r"\.md$")
    #: the figure the steps produce (PNG), or none
    figure: str | None = Field(None, pattern=r"\.png$")


class ReproduceConfig(BaseModel):
    """The whole file."""

    model_config = ConfigDict(extra="forbid")
    #: the heading of the published page
    title: str = Field(min_length=1)
    #: a paragraph under the heading: what the table is, where docs/results.md discusses it
    about: str | None = None
    #: placeholders of the config: a string, or a list that a step's ``each`` repeats over
    vars: dict[str, Value] = {}
    #: their values in the --smoke form (keys of ``vars``)
    smoke_vars: dict[str, Value] = {}
    step: list[Step] = Field(min_length=1)
    publish: Publish

    @model_validator(mode="after")
    def _placeholders(self) -> ReproduceConfig:
        for k in self.vars:
            if k in BUILTINS or not _PLACEHOLDER.fullmatch(f"{{{k}}}"):
                raise _PlaceError(
                    ("vars", k),
                    f"a variable name is an identifier other than {', '.join(BUILTINS)}",
                )
            if isinstance(self.vars[k], str):
                _check_text(self.vars[k], set(BUILTINS), set(), ("vars", k))
        for k, v in self.smoke_vars.items():
            if k not in self.vars:
                raise _PlaceError(
                    ("smoke_vars", k), f"not a key of [vars] ({_names(self.vars) or 'none'})"
                )
            if isinstance(v, list) != isinstance(self.vars[k], list):
                kind = "a list" if isinstance(self.vars[k], list) else "a string"
                raise _PlaceError(("smoke_vars", k), f"[vars] has {kind}; give the same kind")
        lists = {k for k, v in (self.vars | self.smoke_vars).items() if isinstance(v, list)}
        strings = set(BUILTINS) | (set(self.vars) - lists)
        for i, s in enumerate(self.step):
            for k in s.each:
                if k not in lists:
                    raise _PlaceError(
                        ("step", i, "each"),
                        f"{k}: not a list of [vars] ({_names(lists) or 'none'})",
                    )
            known = strings | set(s.each)
            for key in ("run", "smoke", "smoke_args"):
                for j, a in enumerate(getattr(s, key) or ()):
                    _check_text(a, known, lists, ("step", i, key, j))
            for key in ("name", "stdout"):
                if (text := getattr(s, key)) is not None:
                    _check_text(text, known, lists, ("step", i, key))
            for key in ("run", "smoke"):
                argv = getattr(s, key)
                if argv is not None and argv[0] not in PROGRAMS:
                    raise _PlaceError(
                        ("step", i, key, 0), f"{argv[0]!r}: a step runs {', '.join(PROGRAMS)}"
                    )
        for key in ("table", "figure"):
            if (text := getattr(self.publish, key)) is not None:
                _check_text(text, strings, lists, ("publish", key))
        return self


class _PlaceError(ValueError):
    """A check of the whole file that knows the key it is about."""

    def __init__(self, loc: tuple, message: str) -> None:
        super().__init__(message)
        self.loc = loc


def _names(keys: Any) -> str:
    return ", ".join(sorted(keys))


def _check_text(text: str, known: set[str], lists: set[str], loc: tuple) -> None:
    for m in _PLACEHOLDER.finditer(text):
        if m[1] in lists and m[1] not in known:
            raise _PlaceError(loc, f"{{{m[1]}}} is a list: name it in the step's each")
        if m[1] not in known:
            raise _PlaceError(loc, f"unknown placeholder {{{m[1]}}}; known: {_names(known)}")


# --- reading, with the line of each key ----------------------------------------------------

def _at(path: Path, where: dict[tuple, int], loc: tuple) -> str:
    line = next((where[loc[:k]] for k in range(len(loc), 0, -1) if loc[:k] in where), None)
    return f"{path}{f':{line}' if line else ''}: {dotted(loc)}"


def load_config(path: Path) -> ReproduceConfig:
    """Read and validate a reproduce config; :class:`ReproduceConfigError` names the file, the
    line and the key of the first problem."""
    if path.suffix != ".toml":
        raise ReproduceConfigError(f"{path}: a reproduce config is a .toml file")
    text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ReproduceConfigError(f"{path}: not valid TOML: {e}") from None
    where = toml_lines(text)
    try:
        return ReproduceConfig.model_validate(data)
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        loc, msg = tuple(err["loc"]), err["msg"]
        cause = (err.get("ctx") or {}).get("error")
        if isinstance(cause, _PlaceError):
            loc, msg = cause.loc, str(cause)
        elif err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif err["type"] == "missing":
            msg = "missing (a required key)"
        more = f" (and {len(e.errors()) - 1} more)" if len(e.errors()) > 1 else ""
        raise ReproduceConfigError(f"{_at(path, where, loc)}: {msg}{more}") from None


# --- the plan: the steps of one form, placeholders filled ----------------------------------


@dataclass(frozen=True)
class Command:
    """One expanded step: what it is called, its argument list as the config gives it (for
    the provenance) and the one to execute."""

    name: str
    argv: list[str]
    stdout: Path | None

    def executable(self) -> list[str]:
        return [*PROGRAMS[self.argv[0]], *self.argv[1:]]


def _fill(text: str, values: dict[str, str]) -> str:
    return _PLACEHOLDER.sub(lambda m: values[m[1]], text)


def _expand_globs(template: str, arg: str, name: str) -> list[str]:
    """A path argument (one that starts with a placeholder, e.g. ``{shared}/data/*.tar.xz``)
    holding ``*``, ``?`` or ``[`` as the sorted paths it matches, like a shell glob (none:
    an error); any other argument as it is."""
    if not (_PATH.match(template) and _GLOB.search(arg)):
        return [arg]
    found = sorted(glob.glob(arg))
    if not found:
        raise BimacsError(f"step {name!r}: no file matches {_shown(arg)}")
    return found


def _values(cfg: ReproduceConfig, out: Path, smoke: bool) -> tuple[dict[str, str], dict]:
    """The string placeholders of a form (filled) and all its variables."""
    base = {"out": str(out), "repo": str(REPO), "shared": str(REPO.parent / "shared")}
    variables = cfg.vars | (cfg.smoke_vars if smoke else {})
    return base | {k: _fill(v, base) for k, v in variables.items() if isinstance(v, str)}, (
        variables
    )


def plan(cfg: ReproduceConfig, out: Path, smoke: bool) -> list[Command]:
    """The commands of the full or the --smoke form, in order, every placeholder filled."""
    values, variables = _values(cfg, out, smoke)
    commands = []
    for s in cfg.step:
        if s.only is not None and s.only != ("smoke" if smoke else "full"):
            continue
        argv_t = ([*(s.smoke or s.run), *s.smoke_args]) if smoke else s.run
        lists = [variables[k] for k in s.each]
        for combo in itertools.product(*lists):
            here = values | dict(zip(s.each, combo, strict=True))
            name = _fill(s.name, here) if s.name else " ".join(argv_t[:2])
            if s.each and (not s.name or not any(f"{{{k}}}" in s.name for k in s.each)):
                name += f" ({', '.join(combo)})"
            argv = [a for t in argv_t for a in _expand_globs(t, _fill(t, here), name)]
            stdout = Path(_fill(s.stdout, here)) if s.stdout else None
            commands.append(Command(name, argv, stdout))
    return commands


def _shown(arg: str) -> str:
    """An argument with the repository's absolute paths relative to its root."""
    return arg.replace(f"{REPO.parent}/shared", "../shared").replace(f"{REPO}/", "")


def shell_line(argv: list[str]) -> str:
    import shlex

    return " ".join(shlex.quote(_shown(a)) for a in argv)


# --- the work folder -------------------------------------------------------------------------


def prepare_out(out: Path, config: Path, smoke: bool) -> bool:
    """Make ``out`` ready: a --smoke run starts from an empty folder (a previous smoke folder
    of the same config is cleared; any other non-empty folder is refused); a full run keeps
    what it finds (its commands skip finished work) unless a smoke run or another config
    wrote it. Returns whether the run continues one that this config began there."""
    marker = out / MARKER
    mine = {"config": str(config.resolve()), "smoke": smoke}
    if out.exists() and any(out.iterdir()):
        try:
            found = json.loads(marker.read_text())
        except (OSError, ValueError):
            found = None
        if found is None:
            if smoke:
                raise BimacsError(
                    f"{out}: not empty and not a work folder of taskgraph "
                    "reproduce; give --out a new or empty folder"
                )
        elif found.get("smoke") and not smoke:
            raise BimacsError(f"{out}: holds a --smoke run; give --out another folder")
        elif found.get("config") != mine["config"]:
            raise BimacsError(
                f"{out}: holds the run of {found.get('config')}; give --out another folder"
            )
        elif smoke:
            shutil.rmtree(out)
        else:
            out.mkdir(parents=True, exist_ok=True)
            marker.write_text(json.dumps(mine) + "\n")
            return True
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(mine) + "\n")
    return False


# --- running ---------------------------------------------------------------------------------


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()[:60]


def _stdout(c: Command, log: BinaryIO) -> contextlib.AbstractContextManager[BinaryIO]:
    """Where a step's standard output goes: its ``stdout`` file, else its log."""
    if c.stdout is None:
        return contextlib.nullcontext(log)
    c.stdout.parent.mkdir(parents=True, exist_ok=True)
    return open(c.stdout, "wb")


def step_env(smoke: bool) -> dict[str, str]:
    """The steps' environment: this one's; a --smoke run's steps compute on one thread each
    (``OMP_NUM_THREADS=1`` unless set), since tiny batches on a shared machine run several
    times slower on two threads than on one."""
    env = dict(os.environ)
    if smoke:
        env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_steps(commands: list[Command], out: Path, quiet: bool, smoke: bool = False) -> list[float]:
    """Run the commands one after the other in the repository root, each one's output in
    ``out/logs/NN-name.log``; their wall times. The first that fails ends the run (exit 1, one
    line naming it, its exit code and its log)."""
    env = step_env(smoke)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    times: list[float] = []
    n = len(commands)
    with CommandProgress(console, quiet) as prog:
        for i, c in enumerate(commands, 1):
            bar = prog.add_task(f"[{i}/{n}] {c.name}", total=1)
            log = logs / f"{i:02d}-{_slug(c.name)}.log"
            t0 = time.perf_counter()
            with open(log, "wb") as err, _stdout(c, err) as stdout:
                err.write(f"$ {shell_line(c.argv)}\n".encode())
                err.flush()
                rc = subprocess.run(
                    c.executable(),
                    cwd=REPO,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    stdout=stdout,
                    stderr=err,
                    check=False,
                ).returncode
            times.append(time.perf_counter() - t0)
            if rc != 0:
                prog.update(bar, description=f"[{i}/{n}] {c.name}: failed")
                fail(
                    f"step {i}/{n} {c.name!r} ({shell_line(c.argv)}) exited with code {rc}; "
                    f"its output: {log}",
                    1,
                )
            prog.update(bar, completed=1)  # the live bar and the plain line show the wall time
    return times


# --- publishing ------------------------------------------------------------------------------


def machine() -> str:
    """The platform, the CPU count, torch's version and the GPU (or "no GPU")."""
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
        version = f"torch {torch.__version__}"
    except ImportError:
        gpu, version = "no GPU", "no torch"
    return f"{platform.platform()}; {os.cpu_count()} CPUs; {version}; {gpu}"


def commit() -> str | None:
    """The checked-out commit, marked where the tree has uncommitted changes; None without git."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True,
                              text=True).stdout  # fmt: skip

    try:
        head = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}{' (with uncommitted changes)' if dirty.strip() else ''}"


def _demoted(markdown: str) -> str:
    """The table's own headings one level down (the page has one title), code left alone."""
    lines, fenced = [], False
    for line in markdown.splitlines():
        fenced ^= line.startswith("```")
        lines.append(f"#{line}" if not fenced and re.match(r"#{1,5} ", line) else line)
    return "\n".join(lines).strip() + "\n"


def _steps(n: int) -> str:
    return f"{n} step{'s' if n != 1 else ''}"


def render(
    cfg: ReproduceConfig,
    command: str,
    commands: list[Command],
    times: list[float],
    total: float,
    table: str,
    figure: str | None,
    smoke: bool,
    code: str | None = None,
    continued: bool = False,
) -> str:
    """The published page: the title, the provenance block, the figure, the table. ``code``:
    the commit the steps ran (:func:`commit` when the run began; default: now)."""
    rows = [
        ("date", datetime.now(UTC).strftime("%Y-%m-%d")),
        ("machine", machine()),
        ("commit", code if code is not None else commit()),
        ("command", f"`{command}`"),
        ("wall time", f"{_clock(total)} " + (
            f"(this invocation, {_steps(len(commands))}; it continued an earlier run in the same "
            "folder, whose finished work it skipped)" if continued
            else f"(the whole run, {_steps(len(commands))})")),
    ]
    head = [f"# {cfg.title}", ""]
    if smoke:
        head += [
            "**A --smoke run** (tiny data and budgets): it checks that the pipeline runs; "
            "its numbers mean nothing.",
            "",
        ]
    head += [
        f"Regenerated by `{command}` (`docs/reproduce.md`); do not edit by hand.",
        "",
        "| | |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rows if v is not None),
        "",
        f"<details><summary>wall time per step ({_steps(len(commands))})</summary>",
        "",
        "| step | command | wall time |",
        "|---|---|---:|",
        *(
            f"| {c.name} | `{shell_line(c.argv)}` | {_clock(t)} |"
            for c, t in zip(commands, times, strict=True)
        ),
        "",
        "</details>",
        "",
    ]
    if cfg.about:
        head += [" ".join(cfg.about.split()), ""]
    if figure:
        head += [f"![{cfg.publish.name}]({figure})", ""]
    return "\n".join(head) + "\n" + _demoted(table)


def command_line(config: Path, smoke: bool = False) -> str:
    """``taskgraph reproduce CONFIG``, the config relative to the repository where it is in it."""
    path = config.resolve()
    shown = path.relative_to(REPO) if path.is_relative_to(REPO) else path
    return f"taskgraph reproduce {shown}{' --smoke' if smoke else ''}"


# --- the command -----------------------------------------------------------------------------


def reproduce(
    config: Annotated[Path, typer.Argument(help="reproduce config (configs/reproduce/*.toml)")],
    smoke: Annotated[
        bool,
        typer.Option(
            "--smoke",
            help="run the small form (tiny data and budgets) to check "
            "that the pipeline runs; never publishes",
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="work folder (default: runs/reproduce/NAME; with --smoke, NAME-smoke)",
        ),
    ] = None,
    publish: Annotated[
        bool, typer.Option(help="copy the table and figure of a full run into --publish-to")
    ] = True,
    publish_to: Annotated[
        Path | None, typer.Option(help="folder a full run publishes into (default: docs/results)")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="print the commands and run nothing")
    ] = False,
    quiet: QuietOpt = False,
) -> None:
    """Regenerate one reported table end to end, from the data to a Markdown table and a
    figure: the config's steps (the toolkit's own commands, which skip finished work, so a
    rerun resumes) into the work folder, then the table with its provenance (date, machine,
    commit, this command, wall times) into docs/results/. Exit code 1 when a step fails."""
    cfg = load_config(config)
    stem = config.stem + ("-smoke" if smoke else "")
    out = (out or REPO / "runs" / "reproduce" / stem).absolute()
    commands = plan(cfg, out, smoke)
    if dry_run:
        for c in commands:
            typer.echo(shell_line(c.argv) + (f" > {_shown(str(c.stdout))}" if c.stdout else ""))
        return
    continued = prepare_out(out, config, smoke)
    t0, code = time.perf_counter(), commit()  # the code the steps run, not what is there later
    times = run_steps(commands, out, quiet, smoke)
    values = _values(cfg, out, smoke)[0]
    produced = [Path(_fill(p, values)) for p in (cfg.publish.table, cfg.publish.figure) if p]
    for p in produced:
        if not p.is_file():
            fail(f"{config}: publish: the steps did not produce {p}", 1)
    name = cfg.publish.name
    figure = f"{name}.png" if cfg.publish.figure else None
    page = render(
        cfg,
        command_line(config, smoke),
        commands,
        times,
        time.perf_counter() - t0,
        produced[0].read_text(encoding="utf-8"),
        figure,
        smoke,
        code,
        continued,
    )
    targets = [out / "published"]
    if publish and not smoke:
        targets.append((publish_to or PUBLISH_ROOT).absolute())
    for folder in targets:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.md").write_text(page, encoding="utf-8")
        if figure:
            shutil.copyfile(produced[1], folder / figure)
    where = targets[-1] / f"{name}.md"
    what = "smoke run" if smoke else "run"
    note = "" if len(targets) > 1 else " (not published)"
    console.print(
        f"{what} done in {_clock(time.perf_counter() - t0)}: {where}{note}",
        soft_wrap=True,
        markup=False,
        highlight=False,
    )
