"""One error tree for formctl: every error the library raises derives from `FormctlError`."""

from __future__ import annotations

__all__ = [
    "FormctlError",
    "ConfigError",
    "StateError",
    "SolverError",
    "SolverNotFoundError",
    "CheckpointError",
]


class FormctlError(Exception):
    """Base class of every error raised by formctl."""


class ConfigError(FormctlError, ValueError):
    """A configuration (scenario, pipeline, CLI flag) is invalid; the message names the field."""


class StateError(FormctlError, ValueError):
    """A state or control array is malformed (wrong shape, NaN); the message names the robot."""


class SolverError(FormctlError, RuntimeError):
    """An optimisation backend failed in a way the caller must know about."""


class SolverNotFoundError(SolverError, ImportError):
    """A QP/NLP backend was asked for by name but is not installed."""


class CheckpointError(FormctlError, ValueError):
    """A checkpoint file is missing, corrupt, or was not written by formctl."""
