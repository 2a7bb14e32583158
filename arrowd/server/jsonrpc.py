"""JSON-RPC 2.0 on the command socket: a request line in, a reply line out, and the methods between.

A message is one JSON object on one line (:func:`encode`; NaN and Inf, which JSON lacks, go out as
null).  :class:`Dispatcher` holds the registered methods, checks each request line (a batch, a
JSON array, is refused with -32600: send one request per line), applies the access rules and runs
the handler: one registered ``inline=True`` in the I/O thread itself (it must return at once:
``status``, ``subscribe``), one registered ``priority=True`` (``stop``, ``estop``) in a pool of its
own that no other request ever occupies, any other in a pool that serves the clients in turn
(``arrowd.server.pool``), so that a long handler (waiting for homing) never stops ``status`` for
other clients and a client that pipelines a thousand requests waits behind its own.  Every error
a handler raises goes back to its client (``arrowd.server.errors``); an unexpected one is logged
with its traceback and answered -32603.

The dispatcher knows a connection only by what it asks of it (``id``, ``peer``, ``read_only``,
``overflow``, ``lock``, ``pending``, ``closed`` and ``push_reply``): the transport's
:class:`~arrowd.server.transport.Connection`.
"""

from __future__ import annotations

import json
import logging
import traceback
from typing import Any, Callable, Iterable

from arrowd.server.access import AccessPolicy
from arrowd.server.errors import ErrorCode, RpcError, error_from_exception
from arrowd.server.pool import FairPool
from arrowd.server.request import Request

log = logging.getLogger("arrowd.server")

MAX_INT_DIGITS = 300     #: longer integers are refused while parsing (float() of them overflows)

Handler = Callable[[Request], Any]


def _json_default(obj: Any) -> Any:
    # numpy arrays and scalars without importing numpy
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _no_nan(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_no_nan(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _no_nan(obj.tolist())
    return obj


def _parse_int(text: str) -> int:
    if len(text) > MAX_INT_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def encode(message: dict) -> bytes:
    """One line of JSON; NaN and Inf (not JSON) become null."""
    try:
        text = json.dumps(message, default=_json_default, allow_nan=False, separators=(",", ":"))
    except ValueError:
        text = json.dumps(_no_nan(message), default=_json_default, allow_nan=False,
                          separators=(",", ":"))
    return text.encode() + b"\n"


def error_reply(rid: Any, code: ErrorCode, message: str, data: Any = None) -> bytes:
    """The line of an error reply to request ``rid`` (None: a request that could not be read)."""
    err: dict[str, Any] = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return encode({"jsonrpc": "2.0", "id": rid, "error": err})


class _Endpoint:
    __slots__ = ("name", "handler", "params", "inline", "priority", "readonly", "audit")

    def __init__(self, name, handler, params, inline, priority, readonly, audit):
        self.name = name
        self.handler = handler
        self.params = None if params is None else frozenset(params)
        self.inline = inline
        self.priority = priority
        self.readonly = readonly
        self.audit = audit


class Dispatcher:
    """The registered methods and the handler pools.

    :param workers: handler threads of the ordinary pool (long handlers each hold one).
    :param priority_workers: handler threads of the priority pool.
    :param access: who may call what (read-only peers).
    :param max_clients: named when a connection past it calls what it may not.
    :param counters: where refused requests are counted (shared with the transport).
    :param wake: called when a pool has queued a reply (wakes the I/O thread).
    :param builtin: the server's own methods: never named as what a connection past the limit
        may call.
    """

    def __init__(self, *, workers: int, priority_workers: int, access: AccessPolicy,
                 max_clients: int, counters: dict, wake: Callable[[], None],
                 builtin: Iterable[str] = ()):
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = workers
        self.priority_workers = priority_workers
        self.access = access
        self.max_clients = max_clients
        self.counters = counters
        self._wake = wake
        self._builtin = frozenset(builtin)
        self._endpoints: dict[str, _Endpoint] = {}
        self._pool: FairPool | None = None
        self._priority: FairPool | None = None

    # ------------------------------------------------------------ registry
    def register(self, name: str, handler: Handler, *, params: Iterable[str] | None = None,
                 inline: bool = False, priority: bool = False, readonly: bool = False,
                 audit: bool = False) -> None:
        """See :meth:`arrowd.server.Server.register`."""
        if name in self._endpoints:
            raise ValueError(f"method {name!r} is already registered")
        if not callable(handler):
            raise TypeError(f"handler for {name!r} is not callable")
        if inline and priority:
            raise ValueError(f"method {name!r}: inline and priority exclude each other")
        self._endpoints[name] = _Endpoint(name, handler, params, inline, priority, readonly, audit)

    def methods(self) -> list[str]:
        return sorted(self._endpoints)

    # ------------------------------------------------------------ pools
    def start(self) -> None:
        """Start both pools' threads."""
        self._pool = FairPool(self.workers, "arrowd-rpc")
        self._priority = FairPool(self.priority_workers, "arrowd-rpc-priority")

    def shutdown(self) -> None:
        """Drop the queued requests; running handlers finish in their threads."""
        for pool in (self._pool, self._priority):
            if pool is not None:
                pool.shutdown()

    def threads(self) -> list:
        out = []
        for pool in (self._pool, self._priority):
            if pool is not None:
                out += pool.threads
        return out

    # ------------------------------------------------------------ replies
    def _queue_reply(self, conn, message: dict) -> None:
        try:
            data = encode(message)
        except (TypeError, ValueError, RecursionError) as exc:
            log.error("reply to %s not serialisable: %s", str(message.get("id"))[:60], exc)
            data = error_reply(message.get("id"), ErrorCode.INTERNAL_ERROR,
                               f"the result could not be encoded as JSON: {exc}")
        conn.push_reply(data)

    def _reply_error(self, conn, rid: Any, code: ErrorCode, message: str, data: Any = None) -> None:
        conn.push_reply(error_reply(rid, code, message, data))

    # ------------------------------------------------------------ requests
    def dispatch(self, conn, line: bytes) -> None:
        """Serve one request line of ``conn``: its reply is queued on ``conn`` now or by a pool."""
        try:
            self._dispatch_line(conn, line)
        except Exception as exc:   # noqa: BLE001 - a request the checks below did not foresee
            self.counters["dispatch_errors"] += 1
            log.error("client %d: a request could not be handled: %s: %s\n%s", conn.id,
                      type(exc).__name__, exc, "".join(traceback.format_exception(exc)))
            self._reply_error(conn, None, ErrorCode.INTERNAL_ERROR,
                              f"the request could not be handled: {type(exc).__name__}")

    def _bad_request(self, conn, rid: Any, code: ErrorCode, message: str) -> None:
        self.counters["bad_requests"] += 1
        self._reply_error(conn, rid, code, message)

    def _dispatch_line(self, conn, line: bytes) -> None:
        try:
            msg = json.loads(line, parse_int=_parse_int)
        except RecursionError:
            self._bad_request(conn, None, ErrorCode.PARSE_ERROR, "JSON nested too deeply")
            return
        except (ValueError, UnicodeDecodeError) as exc:
            self._bad_request(conn, None, ErrorCode.PARSE_ERROR, f"not valid JSON: {exc}"[:300])
            return
        if isinstance(msg, list):
            self._bad_request(conn, None, ErrorCode.INVALID_REQUEST,
                              "batches are not supported; send one request object per line")
            return
        if not isinstance(msg, dict):
            self._bad_request(conn, None, ErrorCode.INVALID_REQUEST,
                              "a request must be a JSON object")
            return
        rid = msg.get("id")
        has_id = "id" in msg
        if has_id and not (rid is None or isinstance(rid, str)
                           or (isinstance(rid, (int, float)) and not isinstance(rid, bool))):
            self._bad_request(conn, None, ErrorCode.INVALID_REQUEST,
                              "'id' must be a string, a number or null")
            return
        if msg.get("jsonrpc") != "2.0":
            self._bad_request(conn, rid, ErrorCode.INVALID_REQUEST, "'jsonrpc' must be \"2.0\"")
            return
        method = msg.get("method")
        if not isinstance(method, str):
            self._bad_request(conn, rid, ErrorCode.INVALID_REQUEST, "'method' must be a string")
            return
        extra = set(msg) - {"jsonrpc", "method", "params", "id"}
        if extra:
            self._bad_request(conn, rid, ErrorCode.INVALID_REQUEST,
                              f"unknown member {sorted(extra)[0][:60]!r} in the request")
            return
        params = msg.get("params", {})
        if not isinstance(params, dict):
            self._bad_request(conn, rid, ErrorCode.INVALID_PARAMS,
                              "'params' must be an object of named parameters")
            return
        ep = self._endpoints.get(method)
        if ep is None:
            self.counters["bad_requests"] += 1
            if has_id:
                self._reply_error(conn, rid, ErrorCode.METHOD_NOT_FOUND,
                                  f"unknown method {method[:60]!r}")
            return
        if conn.overflow and not (ep.inline or ep.priority):
            self._reply_error(conn, rid, ErrorCode.OVERLOADED,
                              f"too many clients ({self.max_clients}, daemon.max_clients): over the "
                              f"limit a connection may call only {', '.join(self._urgent())}")
            return
        if conn.read_only and not ep.readonly:
            self.counters["forbidden"] += 1
            log.warning("client %d (%s, read-only) refused %s", conn.id, conn.peer, method)
            self._reply_error(conn, rid, ErrorCode.FORBIDDEN, self.access.refusal(method))
            return
        if ep.audit:
            log.info("client %d (%s) calls %s%s", conn.id, conn.peer, method,
                     f" ({', '.join(sorted(map(str, params))[:8])})" if params else "")
        req = Request(method, params, rid, conn)
        if ep.inline:
            self._call(ep, req, has_id)
            return
        pool = self._priority if ep.priority else self._pool
        assert pool is not None
        with conn.lock:
            conn.pending += 1
        try:
            pool.submit(conn.id, self._call_and_wake, ep, req, has_id)
        except RuntimeError:
            with conn.lock:
                conn.pending -= 1
            self._reply_error(conn, rid, ErrorCode.UNAVAILABLE, "the server is shutting down")

    def _urgent(self) -> list[str]:
        return sorted(n for n, ep in self._endpoints.items()
                      if (ep.inline or ep.priority) and n not in self._builtin)

    def _call_and_wake(self, ep: _Endpoint, req: Request, has_id: bool) -> None:
        try:
            self._call(ep, req, has_id)
        finally:
            with req.connection.lock:
                req.connection.pending -= 1
            self._wake()

    def _call(self, ep: _Endpoint, req: Request, has_id: bool) -> None:
        conn = req.connection
        try:
            if ep.params is not None:
                req.check_allowed(ep.params)
            result = ep.handler(req)
        except BaseException as exc:   # noqa: BLE001 - every error goes back to the client
            err = error_from_exception(exc)
            if err is None:
                log.error("method %r raised %s: %s\n%s", ep.name, type(exc).__name__, exc,
                          "".join(traceback.format_exception(exc)))
                err = RpcError(f"{ep.name} failed unexpectedly: {type(exc).__name__}: {exc}"[:500],
                               ErrorCode.INTERNAL_ERROR)
                if not isinstance(exc, Exception):
                    raise
            if has_id and not conn.closed:
                self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "error": err.to_json()})
            return
        if has_id and not conn.closed:
            self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "result": result})
