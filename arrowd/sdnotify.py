"""systemd's sd_notify protocol (READY=1, WATCHDOG=1, STATUS=..., STOPPING=1,
EXTEND_TIMEOUT_USEC=...) on $NOTIFY_SOCKET.

A datagram to a Unix socket; no dependency.  Without $NOTIFY_SOCKET every call does nothing.
A start-up that compiles numba's kernels (a first start, an empty ``loop.numba_cache_dir``) may
outlive the unit's ``TimeoutStartSec``: :meth:`Notifier.extending` keeps moving that timeout on
while it compiles, so a slow machine is not killed for being slow.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading


class Notifier:
    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        self._addr = None
        self._sock = None
        if addr:
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = os.environ.get("WATCHDOG_USEC")
        #: seconds between watchdog pings (half the configured WatchdogSec), None when unset
        self.watchdog_interval_s = int(usec) / 2e6 if usec and usec.isdigit() else None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> None:
        if self._sock is None:
            return
        try:                      # never blocking: a listener that does not read must not stall us
            self._sock.sendto("\n".join(fields).encode(), socket.MSG_DONTWAIT, self._addr)
        except OSError:
            pass

    def ready(self, status: str = "") -> None:
        self.notify("READY=1", f"STATUS={status}" if status else "STATUS=ready")

    def watchdog(self) -> None:
        self.notify("WATCHDOG=1")

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def extend_timeout(self, seconds: float) -> None:
        """systemd's start (or stop) timeout: at least ``seconds`` from now."""
        self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    @contextlib.contextmanager
    def extending(self, seconds: float):
        """While the body runs (a compile in the main thread, which does not return to us until it
        ends), :meth:`extend_timeout` by ``seconds`` at once and every third of it, from SIGALRM
        (an interval timer: no thread, so a fork after the body still finds this process's one
        thread).  Outside the main thread, or without $NOTIFY_SOCKET, once or not at all."""
        if self._sock is None:
            yield
            return
        self.extend_timeout(seconds)
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = signal.signal(signal.SIGALRM, lambda *_: self.extend_timeout(seconds))
        signal.setitimer(signal.ITIMER_REAL, seconds / 3, seconds / 3)
        try:
            yield
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
