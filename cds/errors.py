"""Errors that the CLI turns into one clear line: exit code 2 for bad input, 1 for the rest."""

from __future__ import annotations


class CdsInputError(ValueError):
    """Bad input from the user: a file, column, row, flag or value. Exit code 2."""


class CdsLoadError(CdsInputError):
    """An artifact that cds refuses to load (pickle, unknown file, shape mismatch)."""


class CdsRuntimeError(RuntimeError):
    """The command failed for a reason other than its input (a worker process died). Exit code 1."""
