"""Exceptions raised by the VNM library (all ``ValueError`` subclasses, mapped to CLI exit codes upstream)."""

from __future__ import annotations


class VnmError(ValueError):
    """Base class of every bad-input error raised by :mod:`pipeline.vnm`."""


class VnmConfigError(VnmError):
    """A configuration field has an invalid value (the message names the field)."""


class CheckpointError(VnmError):
    """A checkpoint file cannot be read or does not match the model layout (missing/unexpected keys)."""


class DatasetError(VnmError):
    """A trajectory or dataset folder is malformed (the message names the file or field)."""


class InputShapeError(VnmError):
    """A tensor or array passed to the library has the wrong shape or dtype (the message names the
    argument)."""
