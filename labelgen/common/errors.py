"""Typed errors for a user's mistake or unusable input.

The message is one line naming the parameter or file, what was found and what was expected.
`param` names the library parameter it is about (e.g. "frames"), so a front end can name its own
flag for it; the CLI prints the line and exits 2, without a traceback.
"""
from __future__ import annotations


class OccError(Exception):
    """Base of every error the CLI reports as one line and exit code 2."""

    def __init__(self, message: str, *, param: str | None = None, value=None):
        super().__init__(message)
        self.param = param
        self.value = value


class DataError(OccError):
    """Bad input data: a dataroot, a table, a sensor file, a path."""


class StoreError(OccError):
    """A store, prediction store or checkpoint that is missing, damaged, incomplete or of another schema."""


class ConfigError(OccError):
    """A parameter value outside what is accepted."""


def check_int(name: str, value, lo: int = 1, note: str = "", numpy: bool = False) -> None:
    """ConfigError naming `name` unless `value` is an int (not a bool; with `numpy` a numpy integer too)
    >= lo; `note` ends the message."""
    if numpy:
        import numpy as np  # only here: this module imports nothing
        ints = (int, np.integer)
    else:
        ints = int
    if isinstance(value, bool) or not isinstance(value, ints) or value < lo:
        raise ConfigError(f"{name} {value!r}: expected an integer >= {lo}{note}", param=name, value=value)
