"""Pacers: when the next cycle starts.  One cycle body, two clocks (docs/ARCHITECTURE.md).

``RealTimePacer`` sleeps to an absolute deadline and spins the last ``spin_s``; it measures the
wake-up latency (how late the cycle started) and counts overruns (a cycle whose work ran past the
next deadline; the missed deadlines are skipped, not caught up).  ``LockstepPacer`` never waits: the
soft plant advances by exactly one period per SYNC, so the run is deterministic.  The process's
real-time settings (SCHED_FIFO, affinity, mlockall, idle pollers, the frozen GC) are
:mod:`arrowd.realtime`'s, which the soft plant's process uses too.
"""

from __future__ import annotations

import time


class LockstepPacer:
    """Simulated time: cycle k starts at k * period, immediately."""

    realtime = False

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.cycle = 0

    def start(self) -> None:
        self.cycle = 0

    def wait(self) -> float:
        """Start the next cycle; returns its wake-up latency in seconds (always 0)."""
        self.cycle += 1
        return 0.0

    def finish(self) -> int:
        """End of the cycle's work; the deadlines it overran (never in lockstep: 0)."""
        return 0

    @property
    def now_s(self) -> float:
        return self.cycle * self.period_s


class RealTimePacer:
    """Monotonic clock, absolute deadlines, sleep then spin."""

    realtime = True

    def __init__(self, period_s: float, spin_s: float = 80e-6):
        self.period_s = period_s
        self.spin_s = spin_s
        self._period_ns = int(round(period_s * 1e9))
        self._spin_ns = int(spin_s * 1e9)
        self._next_ns = 0
        self._t0_ns = 0
        self.cycle = 0
        self.skipped = 0

    def start(self) -> None:
        self._t0_ns = time.monotonic_ns()
        self._next_ns = self._t0_ns + self._period_ns
        self.cycle = 0

    def wait(self) -> float:
        mono = time.monotonic_ns
        target = self._next_ns
        remaining = target - mono() - self._spin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        now = mono()
        while now < target:
            now = mono()
        self.cycle += 1
        self._next_ns = target + self._period_ns
        return (now - target) * 1e-9

    def finish(self) -> int:
        """The deadlines the work ran past (0: none); they are skipped, not caught up, so the next
        cycle starts that many periods late."""
        now = time.monotonic_ns()
        if now <= self._next_ns:
            return 0
        missed = (now - self._next_ns) // self._period_ns + 1
        self.skipped += missed
        self._next_ns += missed * self._period_ns
        return int(missed)

    @property
    def now_s(self) -> float:
        return (time.monotonic_ns() - self._t0_ns) * 1e-9

    def deadlines_until(self, t_ns: int) -> int:
        """How many deadlines fall between :meth:`start` and the monotonic time ``t_ns``."""
        return max(0, (t_ns - self._t0_ns) // self._period_ns)


def make_pacer(kind: str, period_s: float, spin_s: float = 80e-6):
    if kind == "lockstep":
        return LockstepPacer(period_s)
    if kind == "realtime":
        return RealTimePacer(period_s, spin_s)
    raise ValueError(f"pacing must be 'lockstep' or 'realtime', got {kind!r}")
