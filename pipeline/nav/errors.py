"""Exceptions raised by the navigation library (all are ``ValueError`` subclasses).

The foundation maps ``ValueError`` subclasses to CLI exit codes; each message names the offending field or
file.
"""

from __future__ import annotations


class NavInputError(ValueError):
    """Bad array/config input to a navigation routine (the message names the field)."""


class WeightsFileError(ValueError):
    """A user-supplied weights file is missing, unreadable or has the wrong keys/shapes (names file and
    key)."""


class NoPathError(ValueError):
    """A* found no collision-free path between the given start and goal (both named in the message)."""


class BlockedEndpointError(NoPathError):
    """Start or goal lies in an occupied cell with no free cell within the snap radius."""
