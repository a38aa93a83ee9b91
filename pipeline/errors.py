"""Exception hierarchy. The CLI turns these into one-line messages and exit codes.

* :class:`UsageError`, :class:`ConfigError`, :class:`InputError` -> exit code 2 (the user's input is wrong).
* :class:`StageFailed` -> exit code 1 (a stage raised while computing).
"""

from __future__ import annotations


class PipelineError(Exception):
    """Base class of every error the pipeline reports to the user."""

    exit_code = 1


class UsageError(PipelineError, ValueError):
    """Bad command line: unknown target, unknown parameter, malformed ``key=value``."""

    exit_code = 2


class ConfigError(PipelineError, ValueError):
    """A configuration value is impossible (names the field)."""

    exit_code = 2


class InputError(PipelineError, ValueError):
    """An input artefact or file is unusable: corrupt/truncated MCAP, missing topic, wrong schema."""

    exit_code = 2


class StageFailed(PipelineError):
    """A stage raised an exception; nothing was cached for it."""

    exit_code = 1

    def __init__(self, stage: str, cause: BaseException) -> None:
        self.stage = stage
        self.cause = cause
        msg = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
        super().__init__(f"stage '{stage}' failed: {type(cause).__name__}: {msg}")
