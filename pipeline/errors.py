"""The one error hierarchy of loctool; the CLI maps each class to an exit code."""

from __future__ import annotations


class LoctoolError(Exception):
    """Root of every error loctool reports to a user (one line, no traceback)."""

    exit_code = 1


class UsageError(LoctoolError):
    """The command line asks for something impossible (exit 2)."""

    exit_code = 2


class ConfigError(LoctoolError):
    """A configuration file or override is invalid (exit 2)."""

    exit_code = 2


class DataError(LoctoolError):
    """The input data cannot be used for the requested run (exit 1)."""

    exit_code = 1


class FormatError(DataError):
    """A file cannot be read: wrong format, truncated, corrupt (exit 1)."""
