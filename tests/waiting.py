"""Waiting in tests for a state, never for a wall-clock margin: poll until it holds, with a
generous upper bound; and the processes a daemon started."""

from __future__ import annotations

import time
from pathlib import Path


def wait_for(pred, what: str, timeout: float, poll_s: float = 0.05):
    """``pred()``'s first true value, polled every ``poll_s``; fails naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)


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
