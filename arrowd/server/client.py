"""A small blocking client of the command socket (used by arrowctl and the tests).

Standard library only, so that ``arrowctl status`` starts fast.
"""

from __future__ import annotations

import collections
import json
import socket
import time
from typing import Any

from arrowd.server.errors import RpcError


class Unreachable(ConnectionError):
    """The daemon's socket cannot be reached, or the connection was lost."""


class Client:
    """``Client(path).call("status")``; errors come back as :class:`RpcError` (code, message, data).

    Notifications that arrive while waiting for a reply are kept; ``next_notification(timeout)``
    returns them (``(topic, params)``) in order.
    """

    def __init__(self, path: str, timeout: float = 10.0):
        self.path = str(path)
        self.timeout = timeout
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout)
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._sock.connect(self.path)
                break
            except BlockingIOError:
                # the listen backlog is full (many clients connecting at once): a Unix socket
                # with a timeout says EAGAIN at once instead of waiting; wait a little and retry
                if time.monotonic() < deadline:
                    time.sleep(0.01)
                    continue
                self._sock.close()
                raise Unreachable(f"cannot reach arrowd at {self.path}: its connection queue stayed "
                                  f"full for {timeout:g} s") from None
            except OSError as exc:
                self._sock.close()
                raise Unreachable(f"cannot reach arrowd at {self.path}: {exc.strerror or exc}") from exc
        self._buf = bytearray()
        self._next_id = 1
        self._notes: collections.deque = collections.deque()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send_raw(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise Unreachable(f"connection to arrowd at {self.path} lost: {exc}") from exc

    def read_message(self, timeout: float | None = None) -> dict | None:
        """The next JSON object the server sends (None on timeout)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                return json.loads(line)
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._sock.settimeout(left)
            else:
                self._sock.settimeout(self.timeout)
            try:
                data = self._sock.recv(262144)
            except socket.timeout:
                if deadline is not None:
                    return None
                raise Unreachable(f"arrowd at {self.path} did not answer within "
                                  f"{self.timeout} s") from None
            except OSError as exc:
                raise Unreachable(f"connection to arrowd at {self.path} lost: {exc}") from exc
            if not data:
                raise Unreachable(f"arrowd at {self.path} closed the connection")
            self._buf += data

    def call(self, method: str, params: dict | None = None, *,
             timeout: float | None = None, **kw: Any) -> Any:
        """Call ``method`` and return its result; raise RpcError for an error reply.

        :param params: the parameters (default: the keyword arguments).
        :param timeout: seconds to wait for this reply (default: the client's timeout).
        :raises Unreachable: no reply in time, or the connection is lost.
        """
        return self.reply(self.send(method, kw if params is None else params), method,
                          timeout=timeout)

    def send(self, method: str, params: dict | None = None) -> int:
        """Send a request without waiting for its reply (:meth:`reply` takes it); its id.  The
        daemon may serve one connection's requests in any order: send the next one only after
        this one's reply when the order matters."""
        rid = self._next_id
        self._next_id += 1
        msg: dict[str, Any] = {"jsonrpc": "2.0", "id": rid, "method": method}
        if params:
            msg["params"] = params
        line = json.dumps(msg, separators=(",", ":"))
        self.send_raw(line.encode() + b"\n")
        return rid

    def reply(self, rid: int, method: str = "request", *, timeout: float | None = None) -> Any:
        """The result of request ``rid`` (:meth:`send`); RpcError for an error reply.

        :raises Unreachable: no reply in time, or the connection is lost.
        """
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            reply = self.read_message(max(0.0, deadline - time.monotonic()))
            if reply is None:
                raise Unreachable(f"arrowd at {self.path} did not answer {method!r} within "
                                  f"{self.timeout if timeout is None else timeout:g} s")
            if "method" in reply and "id" not in reply:
                self._notes.append((reply["method"], reply.get("params")))
                continue
            if reply.get("id") != rid and not (reply.get("id") is None and "error" in reply):
                continue
            # an error without an id: the server refused the connection or could not read the
            # request (too many clients, a line too long): it is this call's answer
            if "error" in reply:
                err = reply["error"]
                raise RpcError(err.get("message", "error"), err.get("code"), err.get("data"))
            return reply.get("result")

    def next_notification(self, timeout: float | None = None) -> tuple[str, Any] | None:
        if self._notes:
            return self._notes.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.read_message(left)
            if msg is None:
                return None
            if "method" in msg and "id" not in msg:
                return msg["method"], msg.get("params")
