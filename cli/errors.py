"""How both command lines (``bimacs``, ``taskgraph``) report an error: one face for all.

Both apps pass a :class:`Commands` subclass (``typer.Typer(cls=...)``), whose ``invoke`` runs
every command and whose ``parse_args`` reads the global options; so a new command is covered
without doing anything. An error becomes one line on stderr:

* what the user caused, exit code 2: ``error: <file or option>: <problem>``. That is a
  :class:`~bimacs_pipeline.errors.BimacsError` (the project's own, whose message names the file
  or the option), an ``OSError`` about a path (one that names a file, or a
  ``FileNotFoundError``, ``PermissionError``, ``IsADirectoryError`` ...) and a usage error of
  typer (a bad option value, an unknown option or command; ``(see `<command> --help`)``).
* anything else is a bug, exit code 3: ``error: internal error: <Type>: <message> (run
  `<program> --debug <command> ...` for the traceback)``.

A reader that closes the output early (``taskgraph reproduce --help | head``) ends the command
quietly with exit code 141 (128 + SIGPIPE, what a shell reports for such a command), not a bug
line (where click meets the closed pipe first, its own quiet exit, code 1).

``<program> --debug <command> ...`` lets the exception through instead (its traceback). There is
deliberately no catch-all for ``ValueError`` or ``KeyError``: a library raise site that knows
the file turns the user's part into a ``BimacsError`` naming it, and what is left is a bug.
"""

from __future__ import annotations

import os
import sys
from typing import Any, ClassVar, NoReturn

import typer
from rich.console import Console
from rich.text import Text
from typer.core import TyperGroup

from bimacs_pipeline.errors import BimacsError

#: the error stream (rich resolves ``sys.stderr`` at each print, so a test runner captures it)
console = Console(stderr=True)


def _base(name: str) -> type[Exception]:
    """One of typer's click exception classes by name: click's own before typer 0.26, the copy
    typer vendors since (standalone click need not be installed, nor imported at start-up)."""
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == name)


#: typer's usage errors (bad option value, missing option, no such command): exit code 2
USAGE_ERROR = _base("UsageError")

#: what a user can cause with an input (an ``OSError`` only when it is about a path: see
#: :func:`is_user_error`, which decides); kept as a tuple for the code that imports it
USER_ERRORS: tuple[type[Exception], ...] = (BimacsError, OSError)


#: the ``OSError`` kinds that are about a path by nature, and their problem in words (for the
#: ones some readers raise naming the path in their text only: pyarrow's)
_PATH_PROBLEMS: dict[type[OSError], str] = {
    FileNotFoundError: "no such file or folder", FileExistsError: "exists already",
    PermissionError: "permission denied", IsADirectoryError: "is a folder",
    NotADirectoryError: "not a folder",
}  # fmt: skip


def is_user_error(e: BaseException) -> bool:
    """Whether ``e`` is the user's to fix (exit code 2) rather than a bug (exit code 3)."""
    if isinstance(e, BimacsError):
        return True
    return isinstance(e, OSError) and (e.filename is not None
                                       or isinstance(e, tuple(_PATH_PROBLEMS)))  # fmt: skip


def error_line(e: BaseException) -> str:
    """An error as one line, naming the file where the error knows it."""
    if isinstance(e, OSError) and e.filename is not None and not isinstance(e, BimacsError):
        msg = f"{e.filename}: {e.strerror or e}"
    elif isinstance(e, OSError) and e.strerror is None and type(e) in _PATH_PROBLEMS:
        msg = f"{e}: {_PATH_PROBLEMS[type(e)]}"
    elif isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        msg = e.args[0]  # str(KeyError) would quote it
    else:
        msg = str(e) or type(e).__name__
    return " ".join(msg.split())


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: <message>`` as one line on stderr and exit with ``code``."""
    console.print(Text.assemble(("error:", "red"), " ", " ".join(message.split())), soft_wrap=True)
    raise typer.Exit(code)


def internal_line(e: BaseException, command: str) -> str:
    """The one line of a bug: its type, its message and how to see its traceback."""
    message = " ".join(str(e).split())
    return (f"internal error: {type(e).__name__}{': ' + message if message else ''} "
            f"(run `{command} ...` for the traceback)")  # fmt: skip


#: the exit code of a command whose reader closed its output (128 + SIGPIPE)
PIPE_CLOSED = 141


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush into the closed pipe
    raises nothing more (Python's documented handling of SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # a test runner's stdout has no descriptor
        pass


class Commands(TyperGroup):
    """A command group reporting every command's errors as the module docstring says; a
    subclass names its ``program`` and its callback takes the ``--debug`` flag."""

    #: the command line's name, for the ``--debug`` hint (a test runner calls it "root")
    program: ClassVar[str] = "command"

    def parse_args(self, ctx: typer.Context, args: list[str]) -> list[str]:
        """The global options; a usage error there is one line too (the no-arguments help is
        passed on: typer prints it)."""
        try:
            return super().parse_args(ctx, args)
        except USAGE_ERROR as e:
            if type(e).__name__ == "NoArgsIsHelpError":
                raise
            self._usage(e)

    def invoke(self, ctx: typer.Context) -> Any:
        """Run the command, mapping what it raises to one line and an exit code."""
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort):
            raise
        except USAGE_ERROR as e:
            self._usage(e)
        except BrokenPipeError:
            _silence_stdout()
            raise typer.Exit(PIPE_CLOSED) from None
        except Exception as e:
            if ctx.params.get("debug"):
                raise
            if is_user_error(e):
                fail(error_line(e))
            command = " ".join(filter(None, (self.program, "--debug", ctx.invoked_subcommand)))
            fail(internal_line(e, command), 3)

    def _usage(self, e: Exception) -> NoReturn:
        """A usage error as one line naming the option, with where to read the options."""
        sub = getattr(e, "ctx", None)
        names = [self.program]
        while sub is not None and sub.parent is not None:  # the command's names below the root
            names.insert(1, sub.info_name or "")
            sub = sub.parent
        message = e.format_message()  # type: ignore[attr-defined]
        fail(f"{message} (see `{' '.join(names)} --help`)", getattr(e, "exit_code", 2))
