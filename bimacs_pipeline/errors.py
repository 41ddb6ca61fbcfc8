"""Errors that name the file and the problem."""

from __future__ import annotations

from pathlib import Path


class BimacsError(Exception):
    """Base class of the toolkit's user-facing errors."""


class IngestError(BimacsError):
    """Bad input: ``where`` names the file (or ``archive:member``), ``problem`` what is wrong."""

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class FormatVersionError(BimacsError):
    """A file written by a format version this code cannot read."""


class InputError(BimacsError, ValueError):
    """A value the user gave (an option, a config entry, the content of a file) that cannot be
    used; the message names the option or the file. Also a ``ValueError``, so that library
    callers that caught one before still do."""


class UnknownNameError(BimacsError, KeyError):
    """A name the user gave (a task, a subject) that is not known, with the known ones. Also a
    ``KeyError`` for library callers; unlike a plain one it prints its message unquoted."""

    def __str__(self) -> str:
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()
