"""Who gets in: the listening socket, accept, the client limit and the descriptors it needs.

The first ``max_clients`` connections are served; past them a new one takes one of
``OVERFLOW_SLOTS`` overflow slots, where it may send a single ``status``, ``stop`` or ``estop``
(the dispatcher refuses anything else with -32005, so that an operator's estop gets through a
flood of connections); past those it is refused at once with -32005.  Running out of file
descriptors in ``accept`` is survived: a reserve descriptor is freed to take the waiting client
and refuse it politely, instead of spinning on a listener that stays readable.  Each peer's
credentials (SO_PEERCRED, ``arrowd.server.access``) are read when it connects.
"""

from __future__ import annotations

import errno
import logging
import os
import resource
import selectors
import socket
import time
from pathlib import Path
from typing import Callable

from arrowd.server.access import AccessPolicy, peer_of
from arrowd.server.connection import Connection
from arrowd.server.errors import ErrorCode
from arrowd.server.jsonrpc import error_reply
from arrowd.server.socketfile import bind as bind_socket

log = logging.getLogger("arrowd.server")

OVERFLOW_SLOTS = 16                 #: connections past max_clients that may still send one status/estop
FD_ERRORS = (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM)
LISTEN_PAUSE_S = 0.1


class Admission:
    """The listening socket of a transport and its rules for a new connection.

    :param occupancy: ``occupancy() -> (connections, of them in overflow slots)``.
    :param add: ``add(conn)`` takes an admitted connection into the transport.
    :param warn: ``warn(kind, message, *args)``: the transport's rate-limited warning.
    """

    def __init__(self, *, max_clients: int, notify_queue: int, access: AccessPolicy,
                 counters: dict, occupancy: Callable[[], tuple[int, int]],
                 add: Callable[[Connection], None], warn: Callable[..., None]):
        self.max_clients = max_clients
        self.notify_queue = notify_queue
        self.access = access
        self.counters = counters
        self._occupancy = occupancy
        self._add = add
        self._warn = warn
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._listening = False
        self._listen_resume = 0.0
        self._reserve_fd = -1
        self._next_id = 1

    def open(self, path: Path, mode: int, group: int | None, backlog: int) -> tuple[int, int]:
        """Make room for the descriptors and bind the socket; its file's (device, inode)."""
        self._check_fd_limit()
        self._listener, inode = bind_socket(path, mode, group, backlog)
        return inode

    def listen(self, sel: selectors.BaseSelector) -> None:
        """Take connections from ``sel``'s loop (an event whose data is ``"listen"``)."""
        self._sel = sel
        self._reserve_fd = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
        sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._listening = True

    def close(self) -> None:
        if self._listening:
            try:
                self._sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
        if self._listener is not None:
            self._listener.close()
        if self._reserve_fd >= 0:
            os.close(self._reserve_fd)
            self._reserve_fd = -1

    def resume(self, now: float) -> None:
        """Listen again once a pause (no descriptor left) is over."""
        if not self._listening and now >= self._listen_resume and self._listener is not None:
            self._sel.register(self._listener, selectors.EVENT_READ, "listen")
            self._listening = True

    def _check_fd_limit(self) -> None:
        """Room for max_clients descriptors: raise the soft RLIMIT_NOFILE if it is lower."""
        need = self.max_clients + OVERFLOW_SLOTS + 64
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        if soft != resource.RLIM_INFINITY and soft < need:
            new = need if hard == resource.RLIM_INFINITY else min(need, hard)
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
            except (ValueError, OSError):
                new = soft
            if new < need:
                log.warning("the descriptor limit (%d) is below what %d clients need (%d): "
                            "accept may run out of descriptors (it is survived)", new,
                            self.max_clients, need)

    # ------------------------------------------------------------ accept
    def accept(self) -> None:
        """Take every waiting client in (or refuse it)."""
        assert self._listener is not None and self._sel is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in FD_ERRORS:
                    self._out_of_descriptors(exc)
                elif exc.errno in (errno.ECONNABORTED, errno.EPROTO, errno.EPERM):
                    continue       # the client gave up before we took it
                else:
                    self.counters["accept_errors"] += 1
                    self._warn("accept_errors", "command socket: accept failed: %s", exc)
                    self._pause_listener()
                return
            try:
                self._admit(sock)
            except Exception:
                sock.close()
                raise

    def _admit(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        connected, in_overflow = self._occupancy()
        overflow = connected - in_overflow >= self.max_clients
        if overflow and in_overflow >= OVERFLOW_SLOTS:
            self.counters["refused_clients"] += 1
            self._warn("refused_clients", "command socket: %d clients connected (the limit); "
                       "refusing new ones", connected)
            self._refuse(sock, f"too many clients: {connected} connected, the limit is "
                               f"{self.max_clients} (daemon.max_clients); try again later")
            return
        peer = peer_of(sock)
        conn = Connection(sock, self._next_id, self.notify_queue, peer=peer,
                          read_only=self.access.read_only(peer), overflow=overflow)
        self._next_id += 1
        if overflow:
            self.counters["overflow_clients"] += 1
        self._add(conn)
        log.debug("client %d connected (%s%s%s)", conn.id, peer,
                  ", read-only" if conn.read_only else "", ", over the limit" if overflow else "")

    @staticmethod
    def _refuse(sock: socket.socket, message: str) -> None:
        """Tell a client we cannot take why, without waiting for it, and close."""
        try:
            sock.setblocking(False)
            sock.send(error_reply(None, ErrorCode.OVERLOADED, message))
        except OSError:
            pass
        finally:
            sock.close()

    def _out_of_descriptors(self, exc: OSError) -> None:
        """EMFILE and friends: free the reserve descriptor, take the waiting client, refuse it
        politely and close it, take the reserve back.  Without a reserve, stop listening briefly
        (the listener stays readable: select would spin)."""
        self.counters["accept_errors"] += 1
        self._warn("accept_errors", "command socket: accept failed: %s", exc)
        if self._reserve_fd >= 0:
            os.close(self._reserve_fd)
            self._reserve_fd = -1
            try:
                sock, _ = self._listener.accept()
            except OSError:
                sock = None
            if sock is not None:
                self._refuse(sock, f"the daemon is out of file descriptors ({exc.strerror}); "
                                   f"try again later")
            try:
                self._reserve_fd = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                pass
        if self._reserve_fd < 0:
            self._pause_listener()

    def _pause_listener(self) -> None:
        if self._listening and self._sel is not None:
            self._sel.unregister(self._listener)
            self._listening = False
        self._listen_resume = time.monotonic() + LISTEN_PAUSE_S
        if self._reserve_fd < 0:
            try:
                self._reserve_fd = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                pass
