"""A reproduce config (``configs/reproduce/*.toml``, format in ``docs/reproduce.md``): its
schema, its loader (every mistake one line naming the file, the key and its line) and its plan,
the command lines it runs with their placeholders filled. ``taskgraph reproduce``
(:mod:`bimacs_taskgraph_cli.taskgraph_reproduce`) runs the plan."""

from __future__ import annotations

import glob
import itertools
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from bimacs_pipeline.config_io import dotted, toml_lines
from bimacs_pipeline.errors import BimacsError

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
    #: a full run also writes the table's first Markdown table, its provenance and the figure
    #: into the README, between ``<!-- reproduce:NAME -->`` and ``<!-- /reproduce:NAME -->``
    readme: bool = False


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


def fill(text: str, values: dict[str, str]) -> str:
    return _PLACEHOLDER.sub(lambda m: values[m[1]], text)


def _expand_globs(template: str, arg: str, name: str) -> list[str]:
    """A path argument (one that starts with a placeholder, e.g. ``{shared}/data/*.tar.xz``)
    holding ``*``, ``?`` or ``[`` as the sorted paths it matches, like a shell glob (none:
    an error); any other argument as it is."""
    if not (_PATH.match(template) and _GLOB.search(arg)):
        return [arg]
    found = sorted(glob.glob(arg))
    if not found:
        raise BimacsError(f"step {name!r}: no file matches {shown_path(arg)}")
    return found


def placeholder_values(cfg: ReproduceConfig, out: Path, smoke: bool) -> tuple[dict[str, str], dict]:
    """The string placeholders of a form (filled) and all its variables."""
    base = {"out": str(out), "repo": str(REPO), "shared": str(REPO.parent / "shared")}
    variables = cfg.vars | (cfg.smoke_vars if smoke else {})
    return base | {k: fill(v, base) for k, v in variables.items() if isinstance(v, str)}, (
        variables
    )


def plan(cfg: ReproduceConfig, out: Path, smoke: bool) -> list[Command]:
    """The commands of the full or the --smoke form, in order, every placeholder filled."""
    values, variables = placeholder_values(cfg, out, smoke)
    commands = []
    for s in cfg.step:
        if s.only is not None and s.only != ("smoke" if smoke else "full"):
            continue
        argv_t = ([*(s.smoke or s.run), *s.smoke_args]) if smoke else s.run
        lists = [variables[k] for k in s.each]
        for combo in itertools.product(*lists):
            here = values | dict(zip(s.each, combo, strict=True))
            name = fill(s.name, here) if s.name else " ".join(argv_t[:2])
            if s.each and (not s.name or not any(f"{{{k}}}" in s.name for k in s.each)):
                name += f" ({', '.join(combo)})"
            argv = [a for t in argv_t for a in _expand_globs(t, fill(t, here), name)]
            stdout = Path(fill(s.stdout, here)) if s.stdout else None
            commands.append(Command(name, argv, stdout))
    return commands


def shown_path(arg: str) -> str:
    """An argument with the repository's absolute paths relative to its root."""
    return arg.replace(f"{REPO.parent}/shared", "../shared").replace(f"{REPO}/", "")


def shell_line(argv: list[str]) -> str:
    import shlex

    return " ".join(shlex.quote(shown_path(a)) for a in argv)


# --- the work folder -------------------------------------------------------------------------
