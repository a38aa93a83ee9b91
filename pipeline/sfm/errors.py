"""Exceptions raised by the SfM library.

Configuration and input problems are :class:`ValueError` subclasses (the caller passed something wrong);
reconstruction failures are :class:`RuntimeError` subclasses (the data did not support a good model).
Every message is one line and names the offending field, file or gate.
"""

from __future__ import annotations


class SfmConfigError(ValueError):
    """An :class:`~pipeline.sfm.config.SfmConfig` field has an invalid value."""


class SfmInputError(ValueError):
    """The images, names, intrinsics or odometry passed to :func:`~pipeline.sfm.run.run_sfm` are invalid."""


class SfmError(RuntimeError):
    """Base class of reconstruction failures."""


class SfmNoModelError(SfmError):
    """COLMAP produced no reconstruction at all."""


class SfmWorkerError(SfmError):
    """The pycolmap worker subprocess crashed (native abort, signal) or reported an exception."""


class SfmGateError(SfmError):
    """A quality gate failed (too few registered images, reconstruction inconsistent with odometry).

    Attributes:
        failures: one short line per failed gate.
    """

    def __init__(self, failures: list[str]) -> None:
        self.failures = tuple(failures)
        super().__init__("SfM quality gate failed: " + "; ".join(failures))


class SfmOdometryError(SfmError):
    """The Sim(3) between the SfM frame and the odometry frame cannot be estimated."""


class SfmGateWarning(UserWarning):
    """Emitted instead of :class:`SfmGateError` when ``gate_mode == "warn"``."""
