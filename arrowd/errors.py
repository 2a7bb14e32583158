"""The error tree of arrowd.

::

    ArrowdError
     +-- ConfigError (ValueError)        bad configuration: file, line, key path, what was expected
     +-- KinematicsError (ValueError)    a pose the model cannot reach or solve
     |    +-- WorkspaceError             a pose outside a workspace limit (names the limit)
     +-- TrajectoryError (ValueError)    a trajectory refused before anything moves (names the sample)
     +-- StateRefused                    a command refused in the current daemon state
     +-- SafetyFault                     a fault raised by the cycle (kind, drive, values)

Errors of the CAN layer live in ``drivers.errors``; they are wrapped once, where arrowd calls drivers.
"""

from __future__ import annotations


class ArrowdError(Exception):
    """Base of every error arrowd raises on purpose."""


class ConfigError(ArrowdError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


class KinematicsError(ArrowdError, ValueError):
    """The model cannot solve a kinematic problem (no real solution, no convergence)."""


class WorkspaceError(KinematicsError):
    """A pose breaks a workspace limit; ``limit`` names which one."""

    def __init__(self, message: str, limit: str):
        super().__init__(message)
        self.limit = limit


class TrajectoryError(ArrowdError, ValueError):
    """A trajectory is refused; the message names the sample (and the file line when known)."""


class StateRefused(ArrowdError):
    """A command is refused in the current state; the message gives the reason.  The cycle, the
    supervisor and the command socket (JSON-RPC -32000) all use this one class."""


class SafetyFault(ArrowdError):
    """A latched safety fault: ``kind`` (e.g. ``following_error``), ``drive`` (1-based or None)."""

    def __init__(self, kind: str, message: str, drive: int | None = None, values: dict | None = None):
        super().__init__(message)
        self.kind = kind
        self.drive = drive
        self.values = dict(values or {})
