"""The command socket of arrowd: JSON-RPC 2.0 on a Unix domain socket (see ``core``).

Standard library only (no numpy), so that ``arrowctl`` imports it fast.
"""

import importlib

from arrowd.server.client import Client, Unreachable
from arrowd.server.errors import (
    CODE_NAMES,
    ErrorCode,
    Failed,
    FaultActive,
    InvalidParams,
    InvalidRequest,
    MethodNotFound,
    RpcError,
    StateRefused,
    TrajectoryRefused,
    error_from_exception,
)

#: the command socket when neither the configuration nor ``--socket`` names one
DEFAULT_SOCKET = "/run/arrowd/arrowd.sock"

#: the server's own modules load when first named (arrowctl needs only the client and the errors)
_LAZY = {"Server": "arrowd.server.core", "encode": "arrowd.server.jsonrpc",
         "DEFAULT_TOPICS": "arrowd.server.notifications",
         "STREAM_TOPICS": "arrowd.server.notifications", "Request": "arrowd.server.request"}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'arrowd.server' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


__all__ = [
    "Server", "Client", "Unreachable", "Request", "encode", "DEFAULT_SOCKET", "DEFAULT_TOPICS",
    "STREAM_TOPICS", "RpcError", "InvalidParams", "InvalidRequest", "MethodNotFound", "StateRefused",
    "FaultActive", "TrajectoryRefused", "Failed", "error_from_exception", "ErrorCode", "CODE_NAMES",
]
