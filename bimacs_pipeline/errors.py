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
