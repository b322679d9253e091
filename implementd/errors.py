"""The exception hierarchy.

One root, :class:`ImplementdError`; each subclass also inherits the built-in it behaves like,
so callers can catch either (python-can's habit). Boundaries re-raise with ``raise ... from err``.
"""

from __future__ import annotations


class ImplementdError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(ImplementdError, ValueError):
    """A configuration value is missing, of the wrong type, or out of range.

    The message names the key.
    """

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


class PathError(ImplementdError, ValueError):
    """A path file does not parse, or the path it describes cannot be followed."""


class GeometryError(ImplementdError, ValueError):
    """An implement geometry is invalid or violates H5 for a path."""


class DbcError(ImplementdError, ValueError):
    """The DBC file is missing, broken, or lacks a message or signal the daemon needs."""


class CanEncodeError(ImplementdError, ValueError):
    """A value could not be encoded into a CAN frame (out of range, missing signal)."""


class ScenarioError(ConfigError):
    """A simulation scenario file is invalid."""
