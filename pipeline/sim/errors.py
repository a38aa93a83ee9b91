"""Exceptions raised by the simulator library (all :class:`ValueError` subclasses).

The foundation maps ``ValueError`` subclasses to the CLI's "bad input" exit code.
"""

from __future__ import annotations


class SimError(ValueError):
    """Base class of every simulator input error."""


class SceneDefinitionError(SimError):
    """A scene definition (TOML) or env name is invalid; the message names the file and field."""


class SceneFileError(SimError):
    """A saved scene folder or a user mesh file is missing, unreadable or malformed."""


class ConfigError(SimError):
    """A simulator config dataclass holds an invalid value; the message names the field."""


class NoFreeSpaceError(SimError):
    """The occupancy grid has no (or not enough) traversable space for the request."""
