"""Hardware interfaces of the cycle (ros2_control style): ``read`` feedback, ``write`` commands.

The cycle never talks CAN itself: it calls a :class:`Hardware`.  ``CanopenHardware`` (in
``arrowd.canopen_hw``) drives real or simulated CiA 402 drives through ``drivers``;
``PlantHardware`` here steps the software plant directly, without a bus, for fast closed-loop tests
and the bench (its drives are ideal: they enable at once and report the CiA 402 statusword of the
state the controlword asks for).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

# CiA 402 statusword values (mask 0x6F) and controlwords (CANOPEN.md)
SW_SWITCH_ON_DISABLED = 0x0040
SW_READY_TO_SWITCH_ON = 0x0021
SW_SWITCHED_ON = 0x0023
SW_OPERATION_ENABLED = 0x0027
SW_QUICK_STOP_ACTIVE = 0x0007
SW_FAULT = 0x0008
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080


class Feedback:
    """Preallocated feedback of one cycle (arrays are overwritten in place every cycle)."""

    def __init__(self, n: int):
        self.position_m = np.zeros(n)                    #: raw drive position (before homing offsets)
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.fresh = np.zeros(n, dtype=bool)             #: which drives' TPDOs arrived this cycle
        self.home_switch = np.zeros(n, dtype=bool)       #: 0x60FD bit 2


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
    def read(self, timeout_s: float) -> Feedback:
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


class PlantHardware(Hardware):
    """The software plant stepped directly, one period per cycle, with ideal drives.

    Same timing as the CAN path (docs/CONVENTIONS.md): the force written in cycle k acts over
    [t_k+1, t_k+2].  Brakes hold every carriage whose drive is not in OPERATION ENABLED.
    """

    def __init__(self, plant):
        self.plant = plant
        self.n = plant.n
        self.fb = Feedback(self.n)
        self._state = np.full(self.n, SW_SWITCH_ON_DISABLED, dtype=np.uint16)
        self._latched_force = np.zeros(self.n)
        self._pending_force = np.zeros(self.n)
        self._pending_cw = np.zeros(self.n, dtype=np.uint16)
        self._braked = np.ones(self.n, dtype=bool)
        self.fail_feedback = np.zeros(self.n, dtype=bool)   #: test hook: drives whose TPDO is lost

    def open(self) -> None:
        pass

    def begin_cycle(self) -> None:
        # SYNC: latch the commands received since the last SYNC, report, then integrate one period
        self._apply_controlwords(self._pending_cw)
        np.copyto(self._latched_force, self._pending_force)
        enabled = self._state == SW_OPERATION_ENABLED
        np.logical_not(enabled, out=self._braked)
        self.fb.position_m[:] = self.plant.measured_positions()
        self.fb.home_switch[:] = self.plant.home_switches()
        self.fb.statusword[:] = self._state
        np.logical_not(self.fail_feedback, out=self.fb.fresh)
        self._latched_force[~enabled] = 0.0
        self.plant.step(self._latched_force, self._braked)

    def read(self, timeout_s: float) -> Feedback:
        return self.fb

    def write(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        np.copyto(self._pending_cw, controlword)
        np.copyto(self._pending_force, force_n)

    def _apply_controlwords(self, cw: np.ndarray) -> None:
        for i in range(self.n):
            s, c = int(self._state[i]), int(cw[i])
            if s == SW_FAULT:
                if c & CW_FAULT_RESET:
                    self._state[i] = SW_SWITCH_ON_DISABLED
                continue
            if c & 0x0002 == 0:                      # disable voltage
                self._state[i] = SW_SWITCH_ON_DISABLED
            elif c & 0x0004 == 0:                    # quick stop
                self._state[i] = SW_QUICK_STOP_ACTIVE if s == SW_OPERATION_ENABLED else SW_SWITCH_ON_DISABLED
            elif c & 0x000F == CW_SHUTDOWN:
                self._state[i] = SW_READY_TO_SWITCH_ON
            elif c & 0x000F == CW_SWITCH_ON and s in (SW_READY_TO_SWITCH_ON, SW_OPERATION_ENABLED, SW_SWITCHED_ON):
                self._state[i] = SW_SWITCHED_ON
            elif c & 0x000F == CW_ENABLE_OPERATION and s == SW_READY_TO_SWITCH_ON:
                self._state[i] = SW_SWITCHED_ON          # 3, then 4 at the next SYNC
            elif c & 0x000F == CW_ENABLE_OPERATION and s in (SW_SWITCHED_ON, SW_OPERATION_ENABLED):
                self._state[i] = SW_OPERATION_ENABLED

    def inject_fault(self, drive_index: int) -> None:
        """Test hook: drive i (0-based) goes to FAULT."""
        self._state[drive_index] = SW_FAULT
