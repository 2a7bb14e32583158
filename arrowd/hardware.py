"""Hardware interfaces of the cycle (ros2_control style): ``read`` feedback, ``write`` commands.

The cycle never talks CAN itself: it calls a :class:`Hardware`.  ``CanopenHardware`` (in
``arrowd.canopen_hw``) drives real or simulated CiA 402 drives through ``drivers``; the tests run
the cycle that way against the soft plant.  (``bench/cycle_timing.py`` has a bus-free Hardware for
its no-bus comparison.)  A feedback object has ``position_m``, ``statusword``, ``fresh`` and
``home_switch`` arrays, overwritten in place every cycle (``drivers.master.Feedback``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

class HardwareEvent:
    """Something the drives reported outside the cyclic data: a lost heartbeat, an EMCY."""

    __slots__ = ("kind", "drive", "message", "values")

    def __init__(self, kind: str, drive: int | None, message: str, values: dict | None = None):
        self.kind = kind          #: "heartbeat_lost" | "emcy" | ...
        self.drive = drive        #: 1-based
        self.message = message
        self.values = values or {}


class Hardware(ABC):
    """What the cycle needs from the drives.  ``open`` and ``close`` run outside the cycle."""

    n: int

    @abstractmethod
    def open(self) -> None:
        """Bring the drives up: boot, configure, NMT start.  Blocking; raises on failure."""

    @abstractmethod
    def begin_cycle(self) -> None:
        """Start a cycle: SYNC (the drives latch and send feedback)."""

    @abstractmethod
    def read(self, timeout_s: float):
        """Collect this cycle's feedback, waiting at most ``timeout_s``."""

    @abstractmethod
    def write(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """Send this cycle's commands (applied by the drives at the next SYNC)."""

    def poll_events(self) -> HardwareEvent | None:
        """One pending event, or None (non-blocking)."""
        return None

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        """Stop talking to the drives; safe to call twice."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
