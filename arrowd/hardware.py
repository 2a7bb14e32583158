"""Hardware interfaces of the cycle (ros2_control style): ``read`` feedback, ``write`` commands.

The cycle never talks CAN or CiA 402 itself.  It asks the hardware for a power state of the drives
(:meth:`Hardware.activate`, :meth:`~Hardware.deactivate`, :meth:`~Hardware.quick_stop`,
:meth:`~Hardware.reset_faults`, :meth:`~Hardware.power_off`) and reads per-drive ``enabled`` and
``faulted`` flags in the feedback; how a drive gets there (controlwords, statusword masks) is the
hardware's business (``arrowd.canopen_hw`` over ``drivers``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from enum import StrEnum
from typing import Callable

import numpy as np

from arrowd.states import FaultKind


class DriveRequest(StrEnum):
    """The power state the cycle asks of every drive."""

    OFF = "off"                  #: power stage off, voltage disabled (the daemon is stopping)
    DISABLED = "disabled"        #: power stage off, ready to be enabled; brakes hold
    ENABLED = "enabled"          #: operation enabled: the drives apply the commanded forces
    QUICK_STOP = "quick_stop"    #: the drives' own quick stop
    FAULT_RESET = "fault_reset"  #: clear drive faults, then DISABLED


class Feedback:
    """One cycle's feedback, overwritten in place by every :meth:`Hardware.read`.

    Arrays of the drives (n,): ``position_m`` (raw encoder position, m), ``fresh`` (a new sample
    arrived this cycle), ``home_switch``, ``enabled`` (the drive applies forces), ``faulted`` (the
    drive reports a fault).  Scalars: ``all_fresh``, ``all_enabled``, ``any_faulted``.
    """

    def __init__(self, n: int):
        self.position_m = np.zeros(n)
        self.fresh = np.zeros(n, dtype=bool)
        self.home_switch = np.zeros(n, dtype=bool)
        self.enabled = np.zeros(n, dtype=bool)
        self.faulted = np.zeros(n, dtype=bool)
        self.all_fresh = False
        self.all_enabled = False
        self.any_faulted = False
        #: the drives' extra TPDO objects' latest values (drivers.settings.extra_columns), shared
        #: with the CANopen codec's feedback (one NaN element where no drive maps one)
        self.extras = np.full(1, np.nan)


class HardwareEvent:
    """Something the drives reported outside the cyclic data: a lost heartbeat, an EMCY."""

    __slots__ = ("kind", "drive", "message", "values")

    def __init__(self, kind: FaultKind, drive: int | None, message: str, values: dict | None = None):
        self.kind = kind          #: the fault it is (the drivers' event kinds map to these)
        self.drive = drive        #: 1-based
        self.message = message
        self.values = values or {}


class Hardware(ABC):
    """What the cycle needs from the drives.  ``open`` and ``close`` run outside the cycle."""

    n: int
    #: the power state asked of the drives; :meth:`write` works toward it
    request: DriveRequest = DriveRequest.DISABLED
    #: called by :meth:`open` with the drives it still awaits (``[{"name", "node", "bus"}]``,
    #: drives powered on late: ``buses.boot_wait_s``), and with ``[]`` once every one is up
    on_awaiting_drives: Callable[[list[dict]], None] | None = None

    @abstractmethod
    def open(self) -> None:
        """Bring the drives up: boot, configure, NMT start.  Blocking; raises on failure."""

    @abstractmethod
    def begin_cycle(self) -> None:
        """Start a cycle (before :meth:`read`)."""

    @abstractmethod
    def read(self, timeout_s: float) -> Feedback:
        """This cycle's feedback (the drives' answer to the last SYNC), waiting at most
        ``timeout_s`` for what is not in yet."""

    @abstractmethod
    def write(self, force_n: np.ndarray) -> None:
        """Send this cycle's commands: forces in N and whatever moves the drives toward
        :attr:`request`; they act from the SYNC that ends the cycle, which also latches the
        next cycle's feedback."""

    @abstractmethod
    def drive_state(self, i: int) -> str:
        """Drive ``i``'s (0-based) state in words, for messages (e.g. its CiA 402 state and
        statusword)."""

    def activate(self) -> None:
        self.request = DriveRequest.ENABLED

    def deactivate(self) -> None:
        self.request = DriveRequest.DISABLED

    def quick_stop(self) -> None:
        self.request = DriveRequest.QUICK_STOP

    def reset_faults(self) -> None:
        self.request = DriveRequest.FAULT_RESET

    def power_off(self) -> None:
        self.request = DriveRequest.OFF

    def poll_events(self) -> HardwareEvent | None:
        """One pending event, or None (non-blocking)."""
        return None

    def status(self) -> dict:
        return {}

    def extra_requests(self) -> dict:
        """Cycle requests this hardware adds to the cycle's table, method -> handler (a soft
        plant's test hooks); real drives add none."""
        return {}

    def close(self) -> None:  # noqa: B027 - a default: hardware with nothing to close
        """Stop talking to the drives; safe to call twice."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
