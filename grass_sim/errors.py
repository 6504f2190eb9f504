"""Errors raised by grass_sim: one root class, one subclass per kind of bad input; and the
one line an entry point prints for any error."""

from __future__ import annotations

import os
from typing import Sequence

DEBUG_ENV = 'GRASS_SIM_DEBUG'
"""Environment variable: set to 1 for full tracebacks instead of one-line errors."""


class GrassSimError(Exception):
    """Root of every error grass_sim raises on purpose."""


class ParameterError(GrassSimError, ValueError):
    """A parameter is out of range or of the wrong kind; the message names it."""


class MeshError(GrassSimError):
    """A vehicle mesh could not be used; the message names the file."""


class FieldTooLargeError(GrassSimError, MemoryError):
    """The field's arrays would not fit in memory; the message gives the bytes needed."""


class BagError(GrassSimError):
    """A bag could not be read or holds nothing usable; the message names the file."""


class OutputError(GrassSimError, OSError):
    """An output file cannot be written (missing or read-only folder); the message names it."""


def debug_wanted(argv: Sequence[str]) -> bool:
    """Whether the user asked for tracebacks (`--debug` in `argv`, or GRASS_SIM_DEBUG=1)."""
    return os.environ.get(DEBUG_ENV, '') not in ('', '0') or '--debug' in argv


def error_line(program: str, exc: BaseException) -> str:
    """The one line a user sees for an error: ours say what is wrong; others say their kind
    and how to get the traceback."""
    if isinstance(exc, GrassSimError):
        return f'{program}: error: {exc}'
    if isinstance(exc, OSError) and exc.strerror:
        where = f': {exc.filename}' if exc.filename else ''
        return f'{program}: error: {exc.strerror}{where}'
    return (f'{program}: error: {type(exc).__name__}: {exc} (run with --debug or '
            f'{DEBUG_ENV}=1 for the traceback)')
