"""Errors of the log readers: each names the file and, where one is at fault, the topic."""

from __future__ import annotations

from pipeline.errors import ConfigError, InputError


class LogError(InputError):
    """A recorded log is unusable: unreadable, no image / camera info / odometry topic, an unknown encoding."""


class LogConfigError(ConfigError):
    """A log setting is impossible (a named topic that is not in the log, a bad period)."""
