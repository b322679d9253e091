"""The exception hierarchy: every error this package raises on purpose is defined here.

One root, :class:`ImplementdError`; each subclass also inherits the built-in it behaves like,
so callers can catch either (python-can's habit): a bad value is a :class:`ValueError`, a
failure to talk to something is an :class:`OSError`. Boundaries (a file read, a socket, a
third-party library) re-raise with ``raise ... from err`` so the cause stays attached.

::

    ImplementdError
    +-- ConfigError (ValueError)        a configuration value; names the dotted key
    |   +-- ScenarioError               a simulation scenario file
    |   +-- UnstableSettingsError       a law/gain/geometry setting whose closed loop is unstable
    +-- PathError (ValueError)          a path file, or a path that cannot be followed
    +-- GeometryError (ValueError)      an implement geometry, or H5 violated
    +-- DbcError (ValueError)           a DBC the daemon cannot use
    +-- CanEncodeError (ValueError)     a value that cannot be put into a CAN frame
    +-- NmeaFormatError (ValueError)    a value that cannot be written as NMEA
    +-- TelemetryError (ValueError)     a telemetry file that does not read
    +-- UsageError (ValueError)         command-line arguments that make no request
    +-- CtlError (OSError)              the daemon cannot be reached, or its reply not understood
    +-- InstanceLockedError (OSError)   another daemon holds the single-instance lock
    +-- OutputError (OSError)           an output file or directory that cannot be written, or
                                        that exists and would be overwritten without --force

The command line prints any of them as one line (``implementd: error: ...``) and exits 2.
"""

from __future__ import annotations

__all__ = [
    "CanEncodeError",
    "ConfigError",
    "CtlError",
    "DbcError",
    "GeometryError",
    "ImplementdError",
    "InstanceLockedError",
    "NmeaFormatError",
    "OutputError",
    "PathError",
    "ScenarioError",
    "TelemetryError",
    "UbxFormatError",
    "UnstableSettingsError",
    "UsageError",
]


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


class ScenarioError(ConfigError):
    """A simulation scenario file is invalid."""


class UnstableSettingsError(ConfigError):
    """A law, gain or geometry setting whose closed loop is unstable or too poorly damped.

    ``limit`` is the boundary of the acceptable range of the gain named by ``key`` (k_y's
    upper bound, kd's lower bound) at the configured damping margin, None when no value is.
    """

    def __init__(self, key: str, reason: str, limit: float | None) -> None:
        super().__init__(key, reason)
        self.limit = limit


class PathError(ImplementdError, ValueError):
    """A path file does not parse, or the path it describes cannot be followed."""


class GeometryError(ImplementdError, ValueError):
    """An implement geometry is invalid or violates H5 for a path."""


class DbcError(ImplementdError, ValueError):
    """The DBC file is missing, broken, or lacks a message or signal the daemon needs."""


class CanEncodeError(ImplementdError, ValueError):
    """A value could not be encoded into a CAN frame (out of range, missing signal)."""


class NmeaFormatError(ImplementdError, ValueError):
    """A value given to one of the NMEA ``format_*`` helpers cannot be written as NMEA."""


class UbxFormatError(ImplementdError, ValueError):
    """A UBX framer/decoder parameter, or a value given to ``protocol.ubx.encode_frame``, is
    invalid."""


class TelemetryError(ImplementdError, ValueError):
    """A telemetry file is missing, has another header, or holds a row that does not parse."""


class UsageError(ImplementdError, ValueError):
    """Arguments that argparse accepted but that do not make a request (exit 2)."""


class CtlError(ImplementdError, OSError):
    """The daemon could not be reached or its reply is not understood (exit 2).

    ``code`` names the case for ``ctl --json`` (docs/control-protocol.md, "Client errors"):
    unreachable, no_reply, connection_lost or bad_reply."""

    def __init__(self, message: str, code: str = "bad_reply") -> None:
        super().__init__(message)
        self.code = code


class InstanceLockedError(ImplementdError, OSError):
    """Another ``implementd run`` holds the single-instance lock (exit 2, before any device
    is opened)."""


class OutputError(ImplementdError, OSError):
    """An output location cannot be written (checked before a long run starts), or a file
    there exists and would be overwritten without ``--force`` (exit 2)."""
