"""Errors that the CLI turns into one clear line and exit code 2."""

from __future__ import annotations


class CdsInputError(ValueError):
    """Bad input from the user: a file, column, row, flag or value. Exit code 2."""


class CdsLoadError(CdsInputError):
    """An artifact that cds refuses to load (pickle, unknown file, shape mismatch)."""
