"""Waiting in tests for a state, never for a wall-clock margin: poll until it holds, with a
generous upper bound; and the processes a daemon started."""

from __future__ import annotations

import os
import time
from pathlib import Path

from arrowd.server import Client, RpcError


def wait_for(pred, what: str, timeout: float, poll_s: float = 0.05):
    """``pred()``'s first true value, polled every ``poll_s``; fails naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)


def wait_status(sock: str, pred, proc, log: Path, what: str, timeout: float) -> dict:
    """The daemon's first ``status`` for which ``pred`` holds; fails at once if the daemon
    ``proc`` exits, and after ``timeout`` s naming ``what``, either with its ``log``'s tail."""
    def seen():
        assert proc.poll() is None, f"arrowd exited with {proc.returncode}:\n{log.read_text()[-3000:]}"
        if not os.path.exists(sock):
            return None
        try:
            with Client(sock, timeout=10) as c:
                st = c.call("status")
        except (OSError, RpcError):
            return None
        return st if pred(st) else None
    try:
        return wait_for(seen, what, timeout)
    except AssertionError as exc:
        if "timed out" in str(exc):
            raise AssertionError(f"no {what} within {timeout} s:\n{log.read_text()[-3000:]}") from None
        raise


def children(pid: int) -> list[int]:
    """The pids of the process's children (every thread's)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def cycle_pid(pid: int) -> int:
    """The pid of daemon ``pid``'s cycle process (named ``arrowd-cycle``, forked or spawned)."""
    for c in children(pid):
        try:
            if Path(f"/proc/{c}/comm").read_text().strip() == "arrowd-cycle":
                return c
        except OSError:
            continue
    raise AssertionError("no cycle process found")
