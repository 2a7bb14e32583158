"""The command socket of arrowd: JSON-RPC 2.0 on a Unix domain socket (see ``core``).

Standard library only (no numpy), so that ``arrowctl`` imports it fast.
"""

from arrowd.server.client import Client, Unreachable
from arrowd.server.core import Server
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
from arrowd.server.jsonrpc import encode
from arrowd.server.notifications import DEFAULT_TOPICS, STREAM_TOPICS
from arrowd.server.request import Request
from arrowd.server.transport import DEFAULT_SOCKET

__all__ = [
    "Server", "Client", "Unreachable", "Request", "encode", "DEFAULT_SOCKET", "DEFAULT_TOPICS",
    "STREAM_TOPICS", "RpcError", "InvalidParams", "InvalidRequest", "MethodNotFound", "StateRefused",
    "FaultActive", "TrajectoryRefused", "Failed", "error_from_exception", "ErrorCode", "CODE_NAMES",
]
