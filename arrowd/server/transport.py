"""The command socket's transport: the I/O thread's select loop and the connections it serves.

One I/O thread (``selectors``) takes new connections in (``arrowd.server.admission``: the
listening socket, the client limit, the descriptors), reads request lines and hands each to
``on_line`` (the JSON-RPC dispatcher), and writes the replies and notifications queued on each
:class:`~arrowd.server.connection.Connection`; other threads wake it through a pipe.

Hostile or broken clients cost only themselves: every exception while serving one connection
closes that connection (logged) and the I/O thread goes on; a line longer than
``max_line_bytes`` (default 1 MiB) gets a -32600 reply and is skipped up to its newline; a
connection with ``max_pending`` requests unanswered or replies unsent is not read until the
client catches up, and one whose unsent replies make no progress for ``write_timeout_s`` is
dropped; a connection in an overflow slot (past ``max_clients``) that sends nothing for
``OVERFLOW_IDLE_S`` is closed.  Replies are never dropped: a client that does not read them is
disconnected instead.
"""

from __future__ import annotations

import collections
import logging
import os
import selectors
import threading
import time
import traceback
from pathlib import Path
from typing import Callable

from arrowd.server import DEFAULT_SOCKET  # noqa: F401 - the server's default, named here too
from arrowd.server.access import AccessPolicy, group_name
from arrowd.server.admission import Admission
from arrowd.server.connection import Connection
from arrowd.server.errors import ErrorCode
from arrowd.server.jsonrpc import error_reply
from arrowd.server.socketfile import check_mode, unlink_own

log = logging.getLogger("arrowd.server")

SOCKET_MODE = 0o660
MAX_LINE_BYTES = 1024 * 1024        #: daemon.max_line_bytes: about 10 000 samples of a ``run``
MAX_CLIENTS = 256                   #: daemon.max_clients
MAX_PENDING = 64                    #: per connection: requests unanswered plus replies unsent
WRITE_TIMEOUT_S = 10.0              #: unsent replies without progress this long: the client is dropped
BACKLOG = 256                       #: listen backlog: 200 clients connecting at once all get in
OVERFLOW_LINE_BYTES = 64 * 1024
OVERFLOW_IDLE_S = 2.0               #: an overflow connection that sends nothing is closed after this
NOTIFY_QUEUE = 512                  #: notifications kept per client before the oldest are dropped
SEND_CHUNK = 256 * 1024
RECV_CHUNK = 65536


class Transport:
    """The socket at ``path`` and its connections, served by one I/O thread.

    :param on_line: ``on_line(conn, line)`` serves one request line (it never raises).
    :param on_close: ``on_close(conn)`` after a connection is closed.
    :param counters: what hostile or broken clients cost (shared with the dispatcher).
    The other parameters are :class:`arrowd.server.Server`'s.
    """

    def __init__(self, path: str | os.PathLike, *, on_line: Callable[[Connection, bytes], None],
                 on_close: Callable[[Connection], None], counters: collections.Counter,
                 access: AccessPolicy, mode: int = SOCKET_MODE, group: int | None = None,
                 max_line_bytes: int = MAX_LINE_BYTES, max_clients: int = MAX_CLIENTS,
                 max_pending: int = MAX_PENDING, write_timeout_s: float = WRITE_TIMEOUT_S,
                 backlog: int = BACKLOG, notify_queue: int = NOTIFY_QUEUE):
        check_mode(mode)
        for name, value in (("max_line_bytes", max_line_bytes), ("max_clients", max_clients),
                            ("max_pending", max_pending)):
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        self.path = Path(path)
        self.on_line = on_line
        self.on_close = on_close
        self.counters = counters
        self.access = access
        self.mode = mode
        self.group = group
        self.max_line_bytes = max_line_bytes
        self.max_pending = max_pending
        self.write_timeout_s = write_timeout_s
        self.backlog = max(backlog, 16)
        self._conns: dict[int, Connection] = {}
        self._overflow = 0
        self._admission = Admission(max_clients=max_clients, notify_queue=notify_queue,
                                    access=access, counters=counters, occupancy=self._occupancy,
                                    add=self._add, warn=self._warn)
        self._sel: selectors.BaseSelector | None = None
        self._wake_r = self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._inode: tuple[int, int] | None = None
        self._last_warning: dict[str, float] = {}
        #: select rounds of the I/O thread (a busy loop would show here)
        self.rounds = 0
        #: an exception that ended the I/O thread (python-can Notifier style), else None
        self.exception: BaseException | None = None

    # ------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Bind the socket and start the I/O thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._inode = self._admission.open(self.path, self.mode, self.group, self.backlog)
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._admission.listen(self._sel)
        self._thread = threading.Thread(target=self._run, name="arrowd-server", daemon=True)
        self._thread.start()
        log.info("command socket listening on %s (mode %04o, group %s%s)", self.path, self.mode,
                 group_name(os.stat(self.path).st_gid),
                 "" if self.access.readonly_gid is None
                 else f", read-only group {group_name(self.access.readonly_gid)}")

    def stop(self, timeout: float) -> bool:
        """End the I/O thread (it closes every connection), remove the socket file; False if it
        was not running or is already stopping."""
        if self._thread is None or self._stopping.is_set():
            return False
        self._stopping.set()
        self.wake()
        self._thread.join(timeout)
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1
        for fd in fds:   # never write to a closed (maybe reused) descriptor from wake()
            try:
                os.close(fd)
            except OSError:
                pass
        unlink_own(self.path, self._inode)
        log.info("command socket closed")
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def connections(self) -> list[Connection]:
        return list(self._conns.values())

    # ------------------------------------------------------------ I/O thread
    def wake(self) -> None:
        """Wake the I/O thread (from any thread): something was queued to send."""
        fd = self._wake_w
        if fd < 0:
            return
        try:
            os.write(fd, b"\0")
        except (BlockingIOError, OSError):
            pass

    def _warn(self, what: str, message: str, *args) -> None:
        """A warning at most once a second per kind (a flood of bad clients must not flood the log)."""
        now = time.monotonic()
        if now - self._last_warning.get(what, -10.0) >= 1.0:
            self._last_warning[what] = now
            log.warning(message + " (%d so far)", *args, self.counters[what])

    def _run(self) -> None:
        sel = self._sel
        assert sel is not None
        try:
            while not self._stopping.is_set():
                try:
                    self._round(sel)
                except Exception:   # noqa: BLE001 - the I/O thread never ends on an error
                    self.counters["io_errors"] += 1
                    log.exception("command socket: error in the I/O loop (serving on)")
                    time.sleep(0.01)
        except BaseException as exc:   # kept for the supervisor, never silent
            self.exception = exc
            log.exception("command socket thread failed")
        finally:
            for conn in list(self._conns.values()):
                self._close(conn)
            self._admission.close()
            sel.close()

    def _round(self, sel: selectors.BaseSelector) -> None:
        self.rounds += 1
        for key, events in sel.select(timeout=0.25):
            if key.data is None:
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except OSError:   # drained (EAGAIN), or closed by stop()
                    pass
            elif key.data == "listen":
                self._admission.accept()
            else:
                conn = key.data
                try:
                    if events & selectors.EVENT_READ and not conn.closed:
                        self._read(conn)
                    if events & selectors.EVENT_WRITE and not conn.closed:
                        self._write(conn)
                except Exception as exc:   # noqa: BLE001 - one client's failure is its own
                    self._drop(conn, exc)
        now = time.monotonic()
        for conn in list(self._conns.values()):
            try:
                if not conn.closed and conn.backlog:
                    self._process_lines(conn)
                if not conn.closed and conn.has_output():
                    self._write(conn)
                if not conn.closed:
                    self._check_timeouts(conn, now)
                if not conn.closed:
                    self._update_interest(conn)
            except Exception as exc:   # noqa: BLE001
                self._drop(conn, exc)
        self._admission.resume(now)

    def _drop(self, conn: Connection, exc: BaseException) -> None:
        self.counters["client_errors"] += 1
        log.error("client %d (%s): %s: %s; closing its connection\n%s", conn.id, conn.peer,
                  type(exc).__name__, exc, "".join(traceback.format_exception(exc)))
        self._close(conn)

    # ------------------------------------------------------------ connections
    def _occupancy(self) -> tuple[int, int]:
        return len(self._conns), self._overflow

    def _add(self, conn: Connection) -> None:
        if conn.overflow:
            self._overflow += 1
        self._conns[conn.id] = conn
        self._sel.register(conn.sock, selectors.EVENT_READ, conn)

    def _check_timeouts(self, conn: Connection, now: float) -> None:
        if conn.stuck_since is not None and now - conn.stuck_since > self.write_timeout_s:
            self.counters["slow_readers_dropped"] += 1
            self._warn("slow_readers_dropped", "command socket: client %d (%s) reads none of its "
                       "%d replies; dropped", conn.id, conn.peer, len(conn.replies))
            self._close(conn)
        elif conn.overflow and conn.requests == 0 and now - conn.accepted > OVERFLOW_IDLE_S:
            self._close(conn)

    def _update_interest(self, conn: Connection) -> None:
        assert self._sel is not None
        reading = not (conn.close_after_write or conn.backlog
                       or conn.outstanding() >= self.max_pending)
        events = selectors.EVENT_READ if reading else 0
        if conn.has_output():
            events |= selectors.EVENT_WRITE
        if events == 0:
            if conn.close_after_write and conn.pending == 0 and not conn.backlog:
                self._close(conn)
            elif conn.registered:   # replies pending: do not spin on an EOF or on a full queue
                self._sel.unregister(conn.sock)
                conn.registered = False
            return
        if not conn.registered:
            self._sel.register(conn.sock, events, conn)
            conn.registered = True
            return
        key = self._sel.get_key(conn.sock)
        if key.events != events:
            self._sel.modify(conn.sock, events, conn)

    def _close(self, conn: Connection) -> None:
        if conn.closed:
            return
        conn.closed = True
        self._conns.pop(conn.id, None)
        if conn.overflow:
            self._overflow -= 1
        try:
            assert self._sel is not None
            if conn.registered:
                self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        conn.rbuf = bytearray()
        with conn.lock:
            conn.replies.clear()
            conn.notes.clear()
            conn.wbuf = bytearray()
        self.on_close(conn)
        log.debug("client %d disconnected", conn.id)

    def _line_limit(self, conn: Connection) -> int:
        return min(self.max_line_bytes, OVERFLOW_LINE_BYTES) if conn.overflow else self.max_line_bytes

    def _read(self, conn: Connection) -> None:
        try:
            data = conn.sock.recv(RECV_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn)
            return
        if not data:   # the client closed its side: finish the replies it waits for, then close
            line = bytes(conn.rbuf)
            conn.rbuf.clear()
            conn.scanned = 0
            if line.strip() and not conn.close_after_write and not conn.discarding:
                self._line(conn, line)
            conn.close_after_write = True
            return
        conn.rbuf += data
        self._process_lines(conn)

    def _process_lines(self, conn: Connection) -> None:
        """Serve the complete lines in ``rbuf`` while the connection has room for replies."""
        limit = self._line_limit(conn)
        while not conn.close_after_write:
            if conn.outstanding() >= self.max_pending:
                conn.backlog = b"\n" in conn.rbuf
                return
            nl = conn.rbuf.find(b"\n", conn.scanned)
            if nl < 0:
                conn.backlog = False
                if len(conn.rbuf) > limit:
                    if not conn.discarding:
                        self._too_long(conn, limit)
                    conn.discarding = True
                    conn.rbuf.clear()
                conn.scanned = len(conn.rbuf)
                return
            line = bytes(conn.rbuf[:nl])
            del conn.rbuf[:nl + 1]
            conn.scanned = 0
            if conn.discarding:           # the end of an overlong line already answered
                conn.discarding = False
                continue
            if len(line) > limit:
                self._too_long(conn, limit)
                continue
            if line.strip():
                self._line(conn, line)
        conn.backlog = False

    def _line(self, conn: Connection, line: bytes) -> None:
        conn.requests += 1
        self.on_line(conn, line)
        if conn.overflow:             # past the limit: one request, then the connection closes
            conn.close_after_write = True

    def _too_long(self, conn: Connection, limit: int) -> None:
        self.counters["overlong_lines"] += 1
        conn.push_reply(error_reply(None, ErrorCode.INVALID_REQUEST,
                                    f"request longer than {limit} bytes (daemon.max_line_bytes); "
                                    f"skipped up to its newline"))
        if conn.overflow:
            conn.close_after_write = True

    def _write(self, conn: Connection) -> None:
        while True:
            if not conn.wbuf:
                conn.take_output(SEND_CHUNK)
                if not conn.wbuf:
                    conn.stuck_since = None
                    return
            try:
                n = conn.sock.send(conn.wbuf)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self._close(conn)
                return
            if n:
                del conn.wbuf[:n]
                conn.stuck_since = None
            if conn.wbuf or n == 0:
                if conn.replies and conn.stuck_since is None:
                    conn.stuck_since = time.monotonic()   # replies wait on a full socket
                return
