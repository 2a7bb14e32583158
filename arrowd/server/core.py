"""The command socket: JSON-RPC 2.0 over a Unix domain socket, one JSON object per line.

:class:`Server` puts three parts together, each in its own module:

- the transport (``arrowd.server.transport``): the socket file with its permissions
  (``socketfile``), accept, the client limit and the descriptors (``admission``), the I/O
  thread's select loop and the connections (``connection``): what a hostile or broken client
  may cost;
- JSON-RPC (``arrowd.server.jsonrpc``): a request line parsed and checked, the methods and
  their handler pools, replies and error codes (``errors``, ``request``);
- notifications (``arrowd.server.notifications``): ``subscribe``/``unsubscribe`` and the
  fan-out of ``notify(topic, params)`` to the subscribers, from any thread, never blocking.

Access (``arrowd.server.access``): the socket file is created with ``mode`` (never
world-writable) and ``group``; each peer's credentials (SO_PEERCRED) are kept, logged for the
methods registered ``audit=True``, and a peer in ``readonly_gid`` may call only the methods
registered ``readonly=True``.
"""

from __future__ import annotations

import collections
import os
import threading
from pathlib import Path
from typing import Any, Iterable

from arrowd.server.access import AccessPolicy
from arrowd.server.connection import Connection
from arrowd.server.jsonrpc import Dispatcher, Handler
from arrowd.server.notifications import DEFAULT_TOPICS, Notifier
from arrowd.server.request import Request
from arrowd.server.socketfile import check_path
from arrowd.server.transport import (
    BACKLOG,
    DEFAULT_SOCKET,
    MAX_CLIENTS,
    MAX_LINE_BYTES,
    MAX_PENDING,
    NOTIFY_QUEUE,
    SOCKET_MODE,
    WRITE_TIMEOUT_S,
    Transport,
)

#: the server's own methods (callable past max_clients, never named as what may be called there)
BUILTIN_METHODS = ("subscribe", "unsubscribe", "server_info")


class Server:
    """A registry of methods served on a Unix socket.

    :param path: socket path; its parent directory is created; a stale socket file of ours is
        removed, a live one (another server answers) raises ``OSError(EADDRINUSE)``, anything else
        (a regular file, a symlink, another user's socket) ``OSError(EEXIST)``.
    :param workers: handler threads (long handlers each hold one while they run).
    :param topics: the notification topics clients may subscribe to.
    :param mode: the socket file's permissions (world-writable modes are refused).
    :param group: the socket file's group id (None: the process's).
    :param readonly_gid: peers in this group may call only ``readonly=True`` methods.
    :param max_line_bytes: longest request line; a longer one gets -32600 and is skipped.
    :param max_clients: connections served; past it see ``arrowd.server.admission``.
    :param max_pending: per connection, requests unanswered plus replies unsent before the
        connection is no longer read.
    :param write_timeout_s: unsent replies that make no progress this long drop the client.
    """

    def __init__(self, path: str | os.PathLike = DEFAULT_SOCKET, *, workers: int = 4,
                 topics: Iterable[str] = DEFAULT_TOPICS, notify_queue: int = NOTIFY_QUEUE,
                 max_line_bytes: int = MAX_LINE_BYTES, mode: int = SOCKET_MODE,
                 group: int | None = None, readonly_gid: int | None = None,
                 max_clients: int = MAX_CLIENTS, max_pending: int = MAX_PENDING,
                 write_timeout_s: float = WRITE_TIMEOUT_S, backlog: int = BACKLOG,
                 priority_workers: int = 2):
        self.access = AccessPolicy(readonly_gid)
        #: what hostile or broken clients cost: counters shown by ``server_info``
        self.counters: collections.Counter = collections.Counter()
        self.transport = Transport(path, on_line=self._on_line, on_close=self._on_close,
                                   counters=self.counters, access=self.access, mode=mode,
                                   group=group, max_line_bytes=max_line_bytes,
                                   max_clients=max_clients, max_pending=max_pending,
                                   write_timeout_s=write_timeout_s, backlog=backlog,
                                   notify_queue=notify_queue)
        self.rpc = Dispatcher(workers=workers, priority_workers=priority_workers,
                              access=self.access, max_clients=max_clients,
                              counters=self.counters, wake=self.transport.wake,
                              builtin=BUILTIN_METHODS)
        self.notifications = Notifier(topics, wake=self.transport.wake)
        self.path = Path(path)
        self.topics = self.notifications.topics
        self.mode = mode
        self.group = group
        self.max_line_bytes = max_line_bytes
        self.max_clients = max_clients
        self.max_pending = max_pending
        self.write_timeout_s = write_timeout_s
        self.register("subscribe", self.notifications.subscribe, params=("topics", "decimation"),
                      inline=True, readonly=True)
        self.register("unsubscribe", self.notifications.unsubscribe, params=(), inline=True,
                      readonly=True)
        self.register("server_info", self._server_info, params=(), inline=True)

    # ------------------------------------------------------------ registry
    def register(self, name: str, handler: Handler, *, params: Iterable[str] | None = None,
                 inline: bool = False, priority: bool = False, readonly: bool = False,
                 audit: bool = False) -> None:
        """Serve ``name`` with ``handler(req) -> result`` (JSON-serialisable).

        :param params: the parameter names the method takes; any other is refused with -32602
            before the handler runs.  ``None``: the handler checks (``req.check_unused()``).
        :param inline: run in the I/O thread (the handler must return at once).
        :param priority: run in the priority pool (``stop``, ``estop``): never behind other work.
        :param readonly: callable by members of the read-only group.
        :param audit: log each call with the peer's pid, uid and gid (motion commands).
        :raises ValueError: if ``name`` is already registered.
        """
        self.rpc.register(name, handler, params=params, inline=inline, priority=priority,
                          readonly=readonly, audit=audit)

    def methods(self) -> list[str]:
        return self.rpc.methods()

    # ------------------------------------------------------------ life cycle
    def start(self) -> "Server":
        """Bind the socket and start serving in a background thread."""
        if self.transport.thread is not None:
            raise RuntimeError("server already started")
        self.rpc.start()
        try:
            self.transport.start()
        except BaseException:
            self.rpc.shutdown()
            raise
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving: close every connection, remove the socket file.  Safe to call twice.

        Handlers still running finish in their threads; their replies are discarded.
        """
        if self.transport.stop(timeout):
            self.rpc.shutdown()

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self.transport.running

    @property
    def exception(self) -> BaseException | None:
        """An exception that ended the I/O thread (python-can Notifier style), else None."""
        return self.transport.exception

    @property
    def rounds(self) -> int:
        """Select rounds of the I/O thread (a busy loop would show here)."""
        return self.transport.rounds

    def threads(self) -> list[threading.Thread]:
        """The server's own threads: the I/O thread and both pools' workers."""
        thread = self.transport.thread
        return ([thread] if thread is not None else []) + self.rpc.threads()

    def check_path(self) -> None:
        """Make way for the socket: create its directory, remove a stale socket of ours; refuse
        (OSError) a live one, a regular file, a symlink or another user's socket.  The daemon
        calls it before it touches any bus; :meth:`start` calls it again."""
        check_path(self.path)

    # ------------------------------------------------------------ notifications
    def notify(self, topic: str, params: Any) -> int:
        """Send a notification ``{"method": topic, "params": params}`` to every subscriber of
        ``topic``.  Never blocks on a client; returns how many clients it was queued for."""
        return self.notifications.notify(topic, params)

    def client_info(self) -> list[dict]:
        return [c.info() for c in self.transport.connections()]

    # ------------------------------------------------------------ the parts' hand-offs
    def _on_line(self, conn: Connection, line: bytes) -> None:
        self.rpc.dispatch(conn, line)

    def _on_close(self, conn: Connection) -> None:
        self.notifications.forget(conn)

    def _server_info(self, req: Request) -> dict:
        return {"methods": self.methods(), "topics": list(self.topics),
                "clients": self.client_info(), "you": req.connection.id,
                "limits": {"max_clients": self.max_clients, "max_line_bytes": self.max_line_bytes,
                           "max_pending": self.max_pending},
                "counters": dict(self.counters),
                "threads": sorted(t.name for t in threading.enumerate())}
