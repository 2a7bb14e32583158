"""The command socket: JSON-RPC 2.0 over a Unix domain socket, one JSON object per line.

Threads: one I/O thread (``selectors``) accepts connections, reads lines, writes replies and
notifications; handlers run in a small thread pool, so a long handler (waiting for homing) never
stops ``status`` for other clients.  A handler registered with ``inline=True`` runs in the I/O
thread itself and must return at once (``status``, ``subscribe``): it is then never queued behind
slow handlers even when every pool thread is busy.

``notify(topic, params)`` may be called from any thread and never blocks on a client: each client
has a bounded queue of notifications; when a client does not read, the oldest are dropped and
counted (``client_info()``, the ``server_info`` method).  Replies are never dropped.

Batches (JSON arrays) are refused with -32600: send one request per line.
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import os
import selectors
import socket
import stat
import threading
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterable

from arrowd.server.errors import (INTERNAL_ERROR, INVALID_PARAMS, INVALID_REQUEST, METHOD_NOT_FOUND,
                                  PARSE_ERROR, UNAVAILABLE, InvalidParams, RpcError,
                                  error_from_exception)
from arrowd.server.request import Request

log = logging.getLogger("arrowd.server")

DEFAULT_SOCKET = "/run/arrowd/arrowd.sock"
#: topics a client may subscribe to unless the server is built with others
DEFAULT_TOPICS = ("state", "fault", "progress", "telemetry")
#: topics that are streams: ``decimation`` applies to them; the others are events, always delivered
STREAM_TOPICS = frozenset({"telemetry"})
SOCKET_MODE = 0o660
MAX_LINE_BYTES = 64 * 1024 * 1024   #: a 9.6 s trajectory at 5 kHz is about 5 MB of JSON
NOTIFY_QUEUE = 512                  #: notifications kept per client before the oldest are dropped
SEND_CHUNK = 256 * 1024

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


def encode(message: dict) -> bytes:
    """One line of JSON; NaN and Inf (not JSON) become null."""
    try:
        text = json.dumps(message, default=_json_default, allow_nan=False, separators=(",", ":"))
    except ValueError:
        text = json.dumps(_no_nan(message), default=_json_default, allow_nan=False,
                          separators=(",", ":"))
    return text.encode() + b"\n"


class _Endpoint:
    __slots__ = ("name", "handler", "params", "inline")

    def __init__(self, name, handler, params, inline):
        self.name = name
        self.handler = handler
        self.params = None if params is None else frozenset(params)
        self.inline = inline


class Connection:
    """One client.  Its subscription and drop counters are read by ``client_info``."""

    def __init__(self, sock: socket.socket, cid: int, queue_len: int):
        self.sock = sock
        self.id = cid
        self.rbuf = bytearray()
        self.wbuf = bytearray()
        self.replies: collections.deque[bytes] = collections.deque()
        self.notes: collections.deque[bytes] = collections.deque(maxlen=queue_len)
        self.lock = threading.Lock()
        self.topics: frozenset[str] = frozenset()
        self.decimation = 1
        self.counters: dict[str, int] = {}
        self.dropped = 0
        self.sent_notifications = 0
        self.pending = 0                 #: requests handed to the pool, not answered yet
        self.registered = True           #: in the selector
        self.closed = False
        self.close_after_write = False   #: stop reading; close once every reply is out

    def has_output(self) -> bool:
        return bool(self.wbuf or self.replies or self.notes)

    def info(self) -> dict:
        return {"id": self.id, "topics": sorted(self.topics), "decimation": self.decimation,
                "queued": len(self.notes), "dropped": self.dropped,
                "sent_notifications": self.sent_notifications}


class Server:
    """A registry of methods served on a Unix socket.

    :param path: socket path; its parent directory is created; a stale socket file is removed, a
        live one (another server answers) raises ``OSError(EADDRINUSE)``.
    :param workers: handler threads (long handlers each hold one while they run).
    :param topics: the notification topics clients may subscribe to.
    """

    def __init__(self, path: str | os.PathLike = DEFAULT_SOCKET, *, workers: int = 4,
                 topics: Iterable[str] = DEFAULT_TOPICS, notify_queue: int = NOTIFY_QUEUE,
                 max_line_bytes: int = MAX_LINE_BYTES, mode: int = SOCKET_MODE):
        self.path = Path(path)
        self.workers = workers
        self.topics = tuple(topics)
        self.notify_queue = notify_queue
        self.max_line_bytes = max_line_bytes
        self.mode = mode
        self._endpoints: dict[str, _Endpoint] = {}
        self._conns: dict[int, Connection] = {}
        self._subscribers: tuple[Connection, ...] = ()   # replaced, never mutated (read lock-free)
        self._sub_lock = threading.Lock()
        self._next_id = 1
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r = self._wake_w = -1
        self._pool: ThreadPoolExecutor | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._inode: tuple[int, int] | None = None
        #: select rounds of the I/O thread (a busy loop would show here)
        self.rounds = 0
        #: an exception that ended the I/O thread (python-can Notifier style), else None
        self.exception: BaseException | None = None
        self.register("subscribe", self._subscribe, params=("topics", "decimation"), inline=True)
        self.register("unsubscribe", self._unsubscribe, params=(), inline=True)
        self.register("server_info", self._server_info, params=(), inline=True)

    # ------------------------------------------------------------ registry
    def register(self, name: str, handler: Handler, *, params: Iterable[str] | None = None,
                 inline: bool = False) -> None:
        """Serve ``name`` with ``handler(req) -> result`` (JSON-serialisable).

        :param params: the parameter names the method takes; any other is refused with -32602
            before the handler runs.  ``None``: the handler checks (``req.check_unused()``).
        :param inline: run in the I/O thread (the handler must return at once).
        :raises ValueError: if ``name`` is already registered.
        """
        if name in self._endpoints:
            raise ValueError(f"method {name!r} is already registered")
        if not callable(handler):
            raise TypeError(f"handler for {name!r} is not callable")
        self._endpoints[name] = _Endpoint(name, handler, params, inline)

    def methods(self) -> list[str]:
        return sorted(self._endpoints)

    # ------------------------------------------------------------ life cycle
    def start(self) -> "Server":
        """Bind the socket and start serving in a background thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._listener = self._bind()
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="arrowd-rpc")
        self._thread = threading.Thread(target=self._run, name="arrowd-server", daemon=True)
        self._thread.start()
        log.info("command socket listening on %s", self.path)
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
        assert self._pool is not None
        self._pool.shutdown(wait=False, cancel_futures=True)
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

    def _bind(self) -> socket.socket:
        path = self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() or path.is_symlink():
            if not stat.S_ISSOCK(path.lstat().st_mode):
                raise OSError(errno.EEXIST, f"{path} exists and is not a socket; not removing it")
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
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o777 & ~self.mode)
        try:
            sock.bind(str(path))
        finally:
            os.umask(old)
        os.chmod(path, self.mode)
        st = path.stat()
        self._inode = (st.st_dev, st.st_ino)
        sock.listen(16)
        sock.setblocking(False)
        return sock

    def _unlink_own_socket(self) -> None:
        try:
            st = self.path.stat()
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
            if t not in self.topics:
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
                "clients": self.client_info(), "you": req.connection.id}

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

    def _run(self) -> None:
        sel = self._sel
        assert sel is not None
        try:
            while not self._stopping.is_set():
                self.rounds += 1
                for key, events in sel.select(timeout=1.0):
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
                        if events & selectors.EVENT_READ and not conn.closed:
                            self._read(conn)
                        if events & selectors.EVENT_WRITE and not conn.closed:
                            self._write(conn)
                for conn in list(self._conns.values()):
                    if not conn.closed and conn.has_output():
                        self._write(conn)
                    if not conn.closed:
                        self._update_interest(conn)
        except BaseException as exc:   # kept for the supervisor, never silent
            self.exception = exc
            log.exception("command socket thread failed")
        finally:
            for conn in list(self._conns.values()):
                self._close(conn)
            try:
                sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
            if self._listener is not None:
                self._listener.close()
            sel.close()

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            sock.setblocking(False)
            conn = Connection(sock, self._next_id, self.notify_queue)
            self._next_id += 1
            self._conns[conn.id] = conn
            self._sel.register(sock, selectors.EVENT_READ, conn)
            log.debug("client %d connected", conn.id)

    def _update_interest(self, conn: Connection) -> None:
        assert self._sel is not None
        events = selectors.EVENT_READ if not conn.close_after_write else 0
        if conn.has_output():
            events |= selectors.EVENT_WRITE
        if events == 0:
            if conn.pending == 0:
                self._close(conn)
            elif conn.registered:   # half-closed, replies pending: do not spin on the EOF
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
        try:
            assert self._sel is not None
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        if conn.topics:
            self._update_subscribers()
        log.debug("client %d disconnected", conn.id)

    def _read(self, conn: Connection) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn)
            return
        if not data:   # the client closed its side: finish the replies it waits for, then close
            line = bytes(conn.rbuf)
            conn.rbuf.clear()
            if line.strip() and not conn.close_after_write:
                self._dispatch(conn, line)
            conn.close_after_write = True
            return
        conn.rbuf += data
        while not conn.close_after_write:
            nl = conn.rbuf.find(b"\n")
            if nl < 0:
                if len(conn.rbuf) > self.max_line_bytes:
                    self._reply_error(conn, None, INVALID_REQUEST,
                                      f"request longer than {self.max_line_bytes} bytes without a newline")
                    conn.rbuf.clear()
                    conn.close_after_write = True
                return
            line = bytes(conn.rbuf[:nl])
            del conn.rbuf[:nl + 1]
            if line.strip():
                self._dispatch(conn, line)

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
                    return
            try:
                n = conn.sock.send(conn.wbuf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._close(conn)
                return
            del conn.wbuf[:n]
            if conn.wbuf:
                return

    # ------------------------------------------------------------ requests
    def _queue_reply(self, conn: Connection, message: dict) -> None:
        try:
            data = encode(message)
        except (TypeError, ValueError) as exc:
            log.error("reply to %s not serialisable: %s", message.get("id"), exc)
            data = encode({"jsonrpc": "2.0", "id": message.get("id"),
                           "error": {"code": INTERNAL_ERROR,
                                     "message": f"the result could not be encoded as JSON: {exc}"}})
        with conn.lock:
            conn.replies.append(data)

    def _reply_error(self, conn: Connection, rid: Any, code: int, message: str, data: Any = None) -> None:
        err: dict[str, Any] = {"code": code, "message": message}
        if data is not None:
            err["data"] = data
        self._queue_reply(conn, {"jsonrpc": "2.0", "id": rid, "error": err})

    def _dispatch(self, conn: Connection, line: bytes) -> None:
        try:
            msg = json.loads(line)
        except (ValueError, UnicodeDecodeError) as exc:
            self._reply_error(conn, None, PARSE_ERROR, f"not valid JSON: {exc}")
            return
        if isinstance(msg, list):
            self._reply_error(conn, None, INVALID_REQUEST,
                              "batches are not supported; send one request object per line")
            return
        if not isinstance(msg, dict):
            self._reply_error(conn, None, INVALID_REQUEST, "a request must be a JSON object")
            return
        rid = msg.get("id")
        has_id = "id" in msg
        if has_id and not (rid is None or isinstance(rid, str)
                           or (isinstance(rid, (int, float)) and not isinstance(rid, bool))):
            self._reply_error(conn, None, INVALID_REQUEST, "'id' must be a string, a number or null")
            return
        if msg.get("jsonrpc") != "2.0":
            self._reply_error(conn, rid, INVALID_REQUEST, "'jsonrpc' must be \"2.0\"")
            return
        method = msg.get("method")
        if not isinstance(method, str):
            self._reply_error(conn, rid, INVALID_REQUEST, "'method' must be a string")
            return
        extra = set(msg) - {"jsonrpc", "method", "params", "id"}
        if extra:
            self._reply_error(conn, rid, INVALID_REQUEST, f"unknown member {sorted(extra)[0]!r} in the request")
            return
        params = msg.get("params", {})
        if not isinstance(params, dict):
            self._reply_error(conn, rid, INVALID_PARAMS,
                              "'params' must be an object of named parameters", None)
            return
        ep = self._endpoints.get(method)
        if ep is None:
            if has_id:
                self._reply_error(conn, rid, METHOD_NOT_FOUND, f"unknown method {method!r}")
            return
        req = Request(method, params, rid, conn)
        if ep.inline:
            self._call(ep, req, has_id)
        else:
            assert self._pool is not None
            with conn.lock:
                conn.pending += 1
            try:
                self._pool.submit(self._call_and_wake, ep, req, has_id)
            except RuntimeError:
                with conn.lock:
                    conn.pending -= 1
                self._reply_error(conn, rid, UNAVAILABLE, "the server is shutting down")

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
                err = RpcError(f"{ep.name} failed unexpectedly: {type(exc).__name__}: {exc}",
                               INTERNAL_ERROR)
                if not isinstance(exc, Exception):
                    raise
            if has_id and not conn.closed:
                self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "error": err.to_json()})
            return
        if has_id and not conn.closed:
            self._queue_reply(conn, {"jsonrpc": "2.0", "id": req.id, "result": result})
