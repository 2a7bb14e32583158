"""The command socket: JSON-RPC 2.0 over a Unix domain socket, one JSON object per line.

Threads: one I/O thread (``selectors``) accepts connections, reads lines, writes replies and
notifications; handlers run in a pool that serves the clients in turn (``arrowd.server.pool``),
so a long handler (waiting for homing) never stops ``status`` for other clients, and a client
that pipelines a thousand requests waits behind its own.  A handler registered with
``inline=True`` runs in the I/O thread itself and must return at once (``status``,
``subscribe``); one registered with ``priority=True`` (``stop``, ``estop``) runs in a pool of its
own that no other request ever occupies.

Hostile or broken clients cost only themselves: every exception while serving one connection
closes that connection (logged) and the I/O thread goes on; a line longer than
``max_line_bytes`` (default 1 MiB) gets a -32600 reply and is skipped up to its newline; a
connection with ``max_pending`` requests unanswered or replies unsent is not read until the
client catches up, and one whose unsent replies make no progress for ``write_timeout_s`` is
dropped; past ``max_clients`` connections a new one may send a single ``status``, ``stop`` or
``estop`` and is refused anything else with -32005 (so an operator's estop gets through a flood
of connections); running out of file descriptors in ``accept`` is survived (a reserve descriptor
lets the server refuse the waiting client politely instead of spinning).

``notify(topic, params)`` may be called from any thread and never blocks on a client: each client
has a bounded queue of notifications; when a client does not read, the oldest are dropped and
counted (``client_info()``, the ``server_info`` method).  Replies are never dropped: a client that
does not read them is disconnected instead.

Access (``arrowd.server.access``): the socket file is created with ``mode`` (never
world-writable) and ``group``, atomically (bound under a temporary name, then renamed); each
peer's credentials (SO_PEERCRED) are kept, logged for the methods registered ``audit=True``, and a
peer in ``readonly_gid`` may call only the methods registered ``readonly=True``.

Batches (JSON arrays) are refused with -32600: send one request per line.
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import os
import resource
import selectors
import socket
import stat
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable

from arrowd.server.access import UNKNOWN_PEER, AccessPolicy, group_name, peer_of
from arrowd.server.errors import (FORBIDDEN, INTERNAL_ERROR, INVALID_PARAMS, INVALID_REQUEST,
                                  METHOD_NOT_FOUND, OVERLOADED, PARSE_ERROR, UNAVAILABLE,
                                  InvalidParams, RpcError, error_from_exception)
from arrowd.server.pool import FairPool
from arrowd.server.request import Request

log = logging.getLogger("arrowd.server")

DEFAULT_SOCKET = "/run/arrowd/arrowd.sock"
#: topics a client may subscribe to unless the server is built with others
DEFAULT_TOPICS = ("state", "fault", "progress", "telemetry")
#: topics that are streams: ``decimation`` applies to them; the others are events, always delivered
STREAM_TOPICS = frozenset({"telemetry"})
SOCKET_MODE = 0o660
MAX_LINE_BYTES = 1024 * 1024        #: daemon.max_line_bytes: about 10 000 samples of a ``run``
MAX_CLIENTS = 256                   #: daemon.max_clients
MAX_PENDING = 64                    #: per connection: requests unanswered plus replies unsent
WRITE_TIMEOUT_S = 10.0              #: unsent replies without progress this long: the client is dropped
BACKLOG = 256                       #: listen backlog: 200 clients connecting at once all get in
OVERFLOW_SLOTS = 16                 #: connections past max_clients that may still send one status/estop
OVERFLOW_LINE_BYTES = 64 * 1024
OVERFLOW_IDLE_S = 2.0               #: an overflow connection that sends nothing is closed after this
NOTIFY_QUEUE = 512                  #: notifications kept per client before the oldest are dropped
SEND_CHUNK = 256 * 1024
RECV_CHUNK = 65536
FD_ERRORS = (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM)
LISTEN_PAUSE_S = 0.1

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


MAX_INT_DIGITS = 300     #: longer integers are refused while parsing (float() of them overflows)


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


class Connection:
    """One client.  Its subscription and drop counters are read by ``client_info``."""

    def __init__(self, sock: socket.socket, cid: int, queue_len: int, *, peer=UNKNOWN_PEER,
                 read_only: bool = False, overflow: bool = False):
        self.sock = sock
        self.id = cid
        self.peer = peer
        self.read_only = read_only
        self.overflow = overflow         #: past max_clients: one status/stop/estop, then closed
        self.accepted = time.monotonic()
        self.rbuf = bytearray()
        self.scanned = 0                 #: bytes of rbuf already searched for a newline
        self.discarding = False          #: skipping the rest of an overlong line
        self.backlog = False             #: complete lines left in rbuf until replies drain
        self.wbuf = bytearray()
        self.replies: collections.deque[bytes] = collections.deque()
        self.notes: collections.deque[bytes] = collections.deque(maxlen=queue_len)
        self.lock = threading.Lock()
        self.topics: frozenset[str] = frozenset()
        self.decimation = 1
        self.counters: dict[str, int] = {}
        self.dropped = 0
        self.sent_notifications = 0
        self.requests = 0
        self.pending = 0                 #: requests handed to a pool, not answered yet
        self.stuck_since: float | None = None   #: replies waiting on a full socket since then
        self.registered = True           #: in the selector
        self.closed = False
        self.close_after_write = False   #: stop reading; close once every reply is out

    def has_output(self) -> bool:
        return bool(self.wbuf or self.replies or self.notes)

    def outstanding(self) -> int:
        return self.pending + len(self.replies)

    def info(self) -> dict:
        return {"id": self.id, "topics": sorted(self.topics), "decimation": self.decimation,
                "queued": len(self.notes), "dropped": self.dropped,
                "sent_notifications": self.sent_notifications, "requests": self.requests,
                "pending": self.pending, "unsent_replies": len(self.replies),
                "peer": {"pid": self.peer.pid, "uid": self.peer.uid, "gid": self.peer.gid},
                "read_only": self.read_only}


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
    :param max_clients: connections served; past it see the module's docstring.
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
        if not 0 <= mode <= 0o777:
            raise ValueError(f"socket mode {mode:o} is not a permission mode (0000-0777)")
        if mode & 0o002:
            raise ValueError(f"socket mode {mode:04o} would make the command socket world-writable "
                             f"(anybody could move the robot); refused")
        for name, value in (("max_line_bytes", max_line_bytes), ("max_clients", max_clients),
                            ("max_pending", max_pending), ("workers", workers)):
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        self.path = Path(path)
        self.workers = workers
        self.priority_workers = priority_workers
        self.topics = tuple(topics)
        self.notify_queue = notify_queue
        self.max_line_bytes = max_line_bytes
        self.max_clients = max_clients
        self.max_pending = max_pending
        self.write_timeout_s = write_timeout_s
        self.backlog = max(backlog, 16)
        self.mode = mode
        self.group = group
        self.access = AccessPolicy(readonly_gid)
        self._endpoints: dict[str, _Endpoint] = {}
        self._conns: dict[int, Connection] = {}
        self._overflow = 0
        self._subscribers: tuple[Connection, ...] = ()   # replaced, never mutated (read lock-free)
        self._sub_lock = threading.Lock()
        self._next_id = 1
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._listening = False
        self._listen_resume = 0.0
        self._reserve_fd = -1
        self._wake_r = self._wake_w = -1
        self._pool: FairPool | None = None
        self._priority: FairPool | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._inode: tuple[int, int] | None = None
        self._last_warning: dict[str, float] = {}
        #: select rounds of the I/O thread (a busy loop would show here)
        self.rounds = 0
        #: what hostile or broken clients cost: counters shown by ``server_info``
        self.counters = collections.Counter()
        #: an exception that ended the I/O thread (python-can Notifier style), else None
        self.exception: BaseException | None = None
        self.register("subscribe", self._subscribe, params=("topics", "decimation"), inline=True,
                      readonly=True)
        self.register("unsubscribe", self._unsubscribe, params=(), inline=True, readonly=True)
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
        if name in self._endpoints:
            raise ValueError(f"method {name!r} is already registered")
        if not callable(handler):
            raise TypeError(f"handler for {name!r} is not callable")
        if inline and priority:
            raise ValueError(f"method {name!r}: inline and priority exclude each other")
        self._endpoints[name] = _Endpoint(name, handler, params, inline, priority, readonly, audit)

    def methods(self) -> list[str]:
        return sorted(self._endpoints)

    # ------------------------------------------------------------ life cycle
    def start(self) -> "Server":
        """Bind the socket and start serving in a background thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._check_fd_limit()
        self._listener = self._bind()
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._reserve_fd = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._listening = True
        self._pool = FairPool(self.workers, "arrowd-rpc")
        self._priority = FairPool(self.priority_workers, "arrowd-rpc-priority")
        self._thread = threading.Thread(target=self._run, name="arrowd-server", daemon=True)
        self._thread.start()
        log.info("command socket listening on %s (mode %04o, group %s%s)", self.path, self.mode,
                 group_name(os.stat(self.path).st_gid),
                 "" if self.access.readonly_gid is None
                 else f", read-only group {group_name(self.access.readonly_gid)}")
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving: close every connection, remove the socket file.  Safe to call twice.

        Handlers still running finish in their threads; their replies are discarded.
        """
        if self._thread is None or self._stopping.is_set():
            return
        self._stopping.set()
        self._wake()
        self._thread.join(timeout)
        for pool in (self._pool, self._priority):
            if pool is not None:
                pool.shutdown()
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1
        for fd in fds:   # never write to a closed (maybe reused) descriptor from notify()
            try:
                os.close(fd)
            except OSError:
                pass
        self._unlink_own_socket()
        log.info("command socket closed")

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def threads(self) -> list[threading.Thread]:
        """The server's own threads: the I/O thread and both pools' workers."""
        out = [self._thread] if self._thread is not None else []
        for pool in (self._pool, self._priority):
            if pool is not None:
                out += pool.threads
        return out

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

    def check_path(self) -> None:
        """Make way for the socket: create its directory, remove a stale socket of ours; refuse
        (OSError) a live one, a regular file, a symlink or another user's socket.  The daemon
        calls it before it touches any bus; :meth:`start` calls it again."""
        path = self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() or path.is_symlink():
            st = path.lstat()
            if not stat.S_ISSOCK(st.st_mode):
                raise OSError(errno.EEXIST, f"{path} exists and is not a socket; not removing it")
            if st.st_uid != os.geteuid():
                raise OSError(errno.EEXIST, f"{path} is a socket of uid {st.st_uid}, not of this "
                                            f"daemon (uid {os.geteuid()}); not removing it")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            probe.settimeout(0.5)
            try:
                probe.connect(str(path))
            except OSError:
                log.info("removing stale socket %s", path)
                path.unlink()
            else:
                raise OSError(errno.EADDRINUSE, f"{path}: another server is listening there")
            finally:
                probe.close()

    def _bind(self) -> socket.socket:
        path = self.path
        self.check_path()
        # bound under a temporary name, given its mode and group, then renamed: no client ever
        # sees the socket with other permissions than the configured ones
        tmp = path.with_name(f".{path.name}.{os.getpid()}.new")
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            old = os.umask(0o777)
            try:
                sock.bind(str(tmp))
            finally:
                os.umask(old)
            if self.group is not None:
                try:
                    os.chown(tmp, -1, self.group)
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot give {path} to group {group_name(self.group)} "
                                             f"(daemon.socket_group): {exc.strerror}") from None
            os.chmod(tmp, self.mode)
            os.rename(tmp, path)
            sock.listen(self.backlog)
        except BaseException:
            sock.close()
            for p in (tmp,):
                try:
                    p.unlink()
                except OSError:
                    pass
            raise
        st = path.stat()
        self._inode = (st.st_dev, st.st_ino)
        sock.setblocking(False)
        return sock

    def _unlink_own_socket(self) -> None:
        try:
            st = self.path.lstat()
            if (st.st_dev, st.st_ino) == self._inode:
                self.path.unlink()
        except OSError:
            pass

    # ------------------------------------------------------------ notifications
    def notify(self, topic: str, params: Any) -> int:
        """Send a notification ``{"method": topic, "params": params}`` to every subscriber of
        ``topic``.  Never blocks on a client; returns how many clients it was queued for."""
        subs = self._subscribers
        if not subs:
            return 0
        data: bytes | None = None
        queued = 0
        stream = topic in STREAM_TOPICS
        for conn in subs:
            if topic not in conn.topics or conn.closed:
                continue
            if stream and conn.decimation > 1:
                n = conn.counters.get(topic, 0)
                conn.counters[topic] = n + 1
                if n % conn.decimation:
                    continue
            if data is None:
                try:
                    data = encode({"jsonrpc": "2.0", "method": topic, "params": params})
                except (TypeError, ValueError) as exc:
                    log.error("notification %r not serialisable: %s", topic, exc)
                    return 0
            with conn.lock:
                if len(conn.notes) == conn.notes.maxlen:
                    conn.dropped += 1
                conn.notes.append(data)
            queued += 1
        if queued:
            self._wake()
        return queued

    def client_info(self) -> list[dict]:
        return [c.info() for c in list(self._conns.values())]

    # ------------------------------------------------------------ built-in methods
    def _subscribe(self, req: Request) -> dict:
        topics = req.list("topics")
        for t in topics:
            if not isinstance(t, str) or t not in self.topics:
                raise InvalidParams(f"parameter 'topics': unknown topic {t!r} "
                                    f"(expected some of {', '.join(self.topics)})", "topics")
        decimation = req.int("decimation", 1, minval=1)
        conn: Connection = req.connection
        conn.topics = frozenset(topics)
        conn.decimation = decimation
        conn.counters = {}
        self._update_subscribers()
        return {"topics": sorted(conn.topics), "decimation": decimation}

    def _unsubscribe(self, req: Request) -> dict:
        conn: Connection = req.connection
        conn.topics = frozenset()
        self._update_subscribers()
        return {"topics": [], "dropped": conn.dropped}

    def _server_info(self, req: Request) -> dict:
        return {"methods": self.methods(), "topics": list(self.topics),
                "clients": self.client_info(), "you": req.connection.id,
                "limits": {"max_clients": self.max_clients, "max_line_bytes": self.max_line_bytes,
                           "max_pending": self.max_pending},
                "counters": dict(self.counters),
                "threads": sorted(t.name for t in threading.enumerate())}

    def _update_subscribers(self) -> None:
        with self._sub_lock:
            self._subscribers = tuple(c for c in self._conns.values() if c.topics and not c.closed)

    # ------------------------------------------------------------ I/O thread
    def _wake(self) -> None:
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
            if self._listening:
                try:
                    sel.unregister(self._listener)
                except (KeyError, ValueError):
                    pass
            if self._listener is not None:
                self._listener.close()
            if self._reserve_fd >= 0:
                os.close(self._reserve_fd)
                self._reserve_fd = -1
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
                self._accept()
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
        if not self._listening and now >= self._listen_resume and self._listener is not None:
            sel.register(self._listener, selectors.EVENT_READ, "listen")
            self._listening = True

    def _drop(self, conn: Connection, exc: BaseException) -> None:
        self.counters["client_errors"] += 1
        log.error("client %d (%s): %s: %s; closing its connection\n%s", conn.id, conn.peer,
                  type(exc).__name__, exc, "".join(traceback.format_exception(exc)))
        self._close(conn)

    def _accept(self) -> None:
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
        overflow = len(self._conns) - self._overflow >= self.max_clients
        if overflow and self._overflow >= OVERFLOW_SLOTS:
            self.counters["refused_clients"] += 1
            self._warn("refused_clients", "command socket: %d clients connected (the limit); "
                       "refusing new ones", len(self._conns))
            self._refuse(sock, f"too many clients: {len(self._conns)} connected, the limit is "
                               f"{self.max_clients} (daemon.max_clients); try again later")
            return
        peer = peer_of(sock)
        conn = Connection(sock, self._next_id, self.notify_queue, peer=peer,
                          read_only=self.access.read_only(peer), overflow=overflow)
        self._next_id += 1
        if overflow:
            self._overflow += 1
            self.counters["overflow_clients"] += 1
        self._conns[conn.id] = conn
        self._sel.register(sock, selectors.EVENT_READ, conn)
        log.debug("client %d connected (%s%s%s)", conn.id, peer, ", read-only" if conn.read_only else "",
                  ", over the limit" if overflow else "")

    @staticmethod
    def _refuse(sock: socket.socket, message: str) -> None:
        """Tell a client we cannot take why, without waiting for it, and close."""
        try:
            sock.setblocking(False)
            sock.send(encode({"jsonrpc": "2.0", "id": None,
                              "error": {"code": OVERLOADED, "message": message}}))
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
        if conn.topics:
            self._update_subscribers()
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
                self._dispatch(conn, line)
            conn.close_after_write = True
            return
        conn.rbuf += data
        self._process_lines(conn)

    def _process_lines(self, conn: Connection) -> None:
        """Dispatch the complete lines in ``rbuf`` while the connection has room for replies."""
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
                self._dispatch(conn, line)
        conn.backlog = False

    def _too_long(self, conn: Connection, limit: int) -> None:
        self.counters["overlong_lines"] += 1
        self._reply_error(conn, None, INVALID_REQUEST,
                          f"request longer than {limit} bytes (daemon.max_line_bytes); skipped "
                          f"up to its newline")
        if conn.overflow:
            conn.close_after_write = True

    def _write(self, conn: Connection) -> None:
        while True:
            if not conn.wbuf:
                with conn.lock:
                    while conn.replies and len(conn.wbuf) < SEND_CHUNK:
                        conn.wbuf += conn.replies.popleft()
                    while conn.notes and len(conn.wbuf) < SEND_CHUNK:
                        conn.wbuf += conn.notes.popleft()
                        conn.sent_notifications += 1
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

    # ------------------------------------------------------------ requests
    def _queue_reply(self, conn: Connection, message: dict) -> None:
        try:
            data = encode(message)
        except (TypeError, ValueError, RecursionError) as exc:
            log.error("reply to %s not serialisable: %s", str(message.get("id"))[:60], exc)
            data = encode({"jsonrpc": "2.0", "id": message.get("id"),
                           "error": {"code": INTERNAL_ERROR,
                                     "message": f"the result could not be encoded as JSON: {exc}"}})
        with conn.lock:
            if not conn.closed:
                conn.replies.append(data)

    def _reply_error(self, conn: Connection, rid: Any, code: int, message: str, data: Any = None) -> None:
        err: dict[str, Any] = {"code": code, "message": message}
        if data is not None:
            err["data"] = data
        self._queue_reply(conn, {"jsonrpc": "2.0", "id": rid, "error": err})

    def _dispatch(self, conn: Connection, line: bytes) -> None:
        conn.requests += 1
        try:
            self._dispatch_line(conn, line)
        except Exception as exc:   # noqa: BLE001 - a request the checks below did not foresee
            self.counters["dispatch_errors"] += 1
            log.error("client %d: a request could not be handled: %s: %s\n%s", conn.id,
                      type(exc).__name__, exc, "".join(traceback.format_exception(exc)))
            self._reply_error(conn, None, INTERNAL_ERROR,
                              f"the request could not be handled: {type(exc).__name__}")
        if conn.overflow:
            conn.close_after_write = True

    def _dispatch_line(self, conn: Connection, line: bytes) -> None:
        try:
            msg = json.loads(line, parse_int=_parse_int)
        except RecursionError:
            self.counters["bad_requests"] += 1
            self._reply_error(conn, None, PARSE_ERROR, "JSON nested too deeply")
            return
        except (ValueError, UnicodeDecodeError) as exc:
            self.counters["bad_requests"] += 1
            self._reply_error(conn, None, PARSE_ERROR, f"not valid JSON: {exc}"[:300])
            return
        if isinstance(msg, list):
            self.counters["bad_requests"] += 1
            self._reply_error(conn, None, INVALID_REQUEST,
                              "batches are not supported; send one request object per line")
            return
        if not isinstance(msg, dict):
            self.counters["bad_requests"] += 1
            self._reply_error(conn, None, INVALID_REQUEST, "a request must be a JSON object")
            return
        rid = msg.get("id")
        has_id = "id" in msg
        if has_id and not (rid is None or isinstance(rid, str)
                           or (isinstance(rid, (int, float)) and not isinstance(rid, bool))):
            self.counters["bad_requests"] += 1
            self._reply_error(conn, None, INVALID_REQUEST, "'id' must be a string, a number or null")
            return
        if msg.get("jsonrpc") != "2.0":
            self.counters["bad_requests"] += 1
            self._reply_error(conn, rid, INVALID_REQUEST, "'jsonrpc' must be \"2.0\"")
            return
        method = msg.get("method")
        if not isinstance(method, str):
            self.counters["bad_requests"] += 1
            self._reply_error(conn, rid, INVALID_REQUEST, "'method' must be a string")
            return
        extra = set(msg) - {"jsonrpc", "method", "params", "id"}
        if extra:
            self.counters["bad_requests"] += 1
            self._reply_error(conn, rid, INVALID_REQUEST,
                              f"unknown member {sorted(extra)[0][:60]!r} in the request")
            return
        params = msg.get("params", {})
        if not isinstance(params, dict):
            self.counters["bad_requests"] += 1
            self._reply_error(conn, rid, INVALID_PARAMS,
                              "'params' must be an object of named parameters", None)
            return
        ep = self._endpoints.get(method)
        if ep is None:
            self.counters["bad_requests"] += 1
            if has_id:
                self._reply_error(conn, rid, METHOD_NOT_FOUND, f"unknown method {method[:60]!r}")
            return
        if conn.overflow and not (ep.inline or ep.priority):
            self._reply_error(conn, rid, OVERLOADED,
                              f"too many clients ({self.max_clients}, daemon.max_clients): over the "
                              f"limit a connection may call only {', '.join(self._urgent())}")
            return
        if conn.read_only and not ep.readonly:
            self.counters["forbidden"] += 1
            log.warning("client %d (%s, read-only) refused %s", conn.id, conn.peer, method)
            self._reply_error(conn, rid, FORBIDDEN, self.access.refusal(method))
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
            self._reply_error(conn, rid, UNAVAILABLE, "the server is shutting down")

    def _urgent(self) -> list[str]:
        return sorted(n for n, ep in self._endpoints.items()
                      if (ep.inline or ep.priority) and n not in ("subscribe", "unsubscribe", "server_info"))

    def _call_and_wake(self, ep: _Endpoint, req: Request, has_id: bool) -> None:
        try:
            self._call(ep, req, has_id)
        finally:
            with req.connection.lock:
                req.connection.pending -= 1
            self._wake()

    def _call(self, ep: _Endpoint, req: Request, has_id: bool) -> None:
        conn: Connection = req.connection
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
                               INTERNAL_ERROR)
                if not isinstance(exc, Exception):
                    raise
            if has_id and not conn.closed:
                self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "error": err.to_json()})
            return
        if has_id and not conn.closed:
            self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "result": result})
