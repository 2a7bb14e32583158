"""JSON-RPC error codes of the arrowd command socket and the exception that carries them.

Standard codes (JSON-RPC 2.0) and arrowd's application codes (-32000 and below), the members of
:class:`ErrorCode`::

    -32700 PARSE_ERROR          the line is not valid JSON
    -32600 INVALID_REQUEST      valid JSON but not a request object (or a batch, which is refused)
    -32601 METHOD_NOT_FOUND     no such method
    -32602 INVALID_PARAMS       a parameter is missing, unknown, of the wrong type or out of range
    -32603 INTERNAL_ERROR       a handler failed unexpectedly (logged with its traceback)
    -32000 STATE_REFUSED        refused in this state ("not homed", "a trajectory is running")
    -32001 FAULT_ACTIVE         a fault is latched; `reset` first
    -32002 TRAJECTORY_REFUSED   a trajectory or target failed validation (data: index, limit)
    -32003 FAILED               an accepted command failed while running (homing found no switch)
    -32004 UNAVAILABLE          the server is shutting down
    -32005 OVERLOADED           too many clients connected, or the daemon is out of file descriptors
    -32006 FORBIDDEN            this client (a member of daemon.readonly_group) may not call that method

Handlers raise :class:`RpcError` (or a subclass); :func:`error_from_exception` also maps arrowd's
own errors (``StateRefused`` -> -32000, ``SafetyFault`` -> -32001, ``TrajectoryError`` and
``KinematicsError`` -> -32002) so handlers may simply let those propagate.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Any

from arrowd.errors import KinematicsError, SafetyFault, StateRefused, TrajectoryError


class ErrorCode(IntEnum):
    """Every code an error reply carries; an ``int`` on the wire (``json`` writes a member as its
    number) and equal to it (``ErrorCode.FORBIDDEN == -32006``)."""

    PARSE_ERROR = -32700
    INVALID_REQUEST = -32600
    METHOD_NOT_FOUND = -32601
    INVALID_PARAMS = -32602
    INTERNAL_ERROR = -32603

    STATE_REFUSED = -32000
    FAULT_ACTIVE = -32001
    TRAJECTORY_REFUSED = -32002
    FAILED = -32003
    UNAVAILABLE = -32004
    OVERLOADED = -32005
    FORBIDDEN = -32006


#: code -> short name, for logs and the CLI
CODE_NAMES = {
    ErrorCode.PARSE_ERROR: "parse error",
    ErrorCode.INVALID_REQUEST: "invalid request",
    ErrorCode.METHOD_NOT_FOUND: "method not found",
    ErrorCode.INVALID_PARAMS: "invalid params",
    ErrorCode.INTERNAL_ERROR: "internal error",
    ErrorCode.STATE_REFUSED: "refused in this state",
    ErrorCode.FAULT_ACTIVE: "fault active",
    ErrorCode.TRAJECTORY_REFUSED: "trajectory refused",
    ErrorCode.FAILED: "failed",
    ErrorCode.UNAVAILABLE: "unavailable",
    ErrorCode.OVERLOADED: "overloaded",
    ErrorCode.FORBIDDEN: "forbidden",
}


class RpcError(Exception):
    """An error returned to the client: ``code``, a one-sentence ``message`` and optional ``data``."""

    code: int = ErrorCode.INTERNAL_ERROR

    def __init__(self, message: str, code: int | None = None, data: Any = None):
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.data = data

    def to_json(self) -> dict:
        err: dict[str, Any] = {"code": self.code, "message": self.message}
        if self.data is not None:
            err["data"] = self.data
        return err


class InvalidRequest(RpcError):
    code = ErrorCode.INVALID_REQUEST


class MethodNotFound(RpcError):
    code = ErrorCode.METHOD_NOT_FOUND


class InvalidParams(RpcError):
    """A bad parameter; ``data`` is ``{"param": name}``."""

    code = ErrorCode.INVALID_PARAMS

    def __init__(self, message: str, param: str | None = None):
        super().__init__(message, data={"param": param} if param is not None else None)
        self.param = param


class FaultActive(RpcError):
    code = ErrorCode.FAULT_ACTIVE


class TrajectoryRefused(RpcError):
    code = ErrorCode.TRAJECTORY_REFUSED


class Failed(RpcError):
    code = ErrorCode.FAILED


def error_from_exception(exc: BaseException) -> RpcError | None:
    """The RpcError for an exception a handler may raise on purpose, or None for an unexpected one."""
    if isinstance(exc, RpcError):
        return exc
    if isinstance(exc, SafetyFault):
        data = {"kind": exc.kind, "drive": exc.drive}
        return FaultActive(str(exc), data=data)
    if isinstance(exc, StateRefused):
        return RpcError(str(exc), ErrorCode.STATE_REFUSED)
    if isinstance(exc, (TrajectoryError, KinematicsError)):
        data = {k: getattr(exc, k) for k in ("index", "limit", "line") if getattr(exc, k, None) is not None}
        return TrajectoryRefused(str(exc), data=data or None)
    return None
