"""Errors raised by grass_sim: one root class, one subclass per kind of bad input."""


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
