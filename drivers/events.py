"""What the drives report outside the cyclic data: heartbeats (consumer), EMCYs, NMT state,
boot-ups; and when the master's own heartbeat (producer) is due.

:class:`DriveEvents` is fed the frames (:meth:`on_heartbeat`, :meth:`on_emcy`) and the clock;
:meth:`poll` returns the :class:`DriveEvent` list since the last call (heartbeat timeouts are
checked there).  No I/O: the master sends the heartbeat frame when :meth:`heartbeat_due` says so.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Callable, Sequence

from canopen.emcy import EmcyError

from drivers.settings import DriveSettings

NMT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

#: CiA 402 / CiA 301 EMCY codes with a meaning of their own (the rest: canopen's class table)
EMCY_MEANINGS = {
    0x0000: "error reset / no error",
    0x2310: "continuous over-current",
    0x8110: "CAN overrun",
    0x8120: "CAN in error passive",
    0x8130: "life guard or heartbeat error (lost the master's heartbeat)",
    0x8140: "recovered from bus off",
    0x8611: "following error",
    0x8612: "reference limit (software position limit)",
}

ERROR_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication",
                       "device profile", "reserved", "manufacturer")


def emcy_meaning(code: int, register: int = 0) -> str:
    text = EMCY_MEANINGS.get(code) or EmcyError(code, register, b"", 0.0).get_desc() or "unknown"
    bits = [name for b, name in enumerate(ERROR_REGISTER_BITS) if register >> b & 1]
    return text + (f" [error register 0x{register:02X}: {', '.join(bits)}]" if register else "")


@dataclass
class DriveEvent:
    """Something a drive reported outside the cyclic data."""

    kind: str            #: heartbeat_lost | emcy | emcy_reset | boot_up | nmt_state
    drive: int           #: 0-based drive index
    node_id: int
    message: str
    code: int = 0        #: EMCY code
    register: int = 0    #: EMCY error register (0x1001)
    data: bytes = b""    #: EMCY manufacturer bytes / heartbeat state


@dataclass
class BusEvent:
    """What a bus's controller reported in an error frame (:mod:`drivers.canerror`)."""

    severity: str        #: fault | warning
    bus: str             #: the bus's name
    message: str         #: names the bus, its channel and the error in words
    error: object = None  #: the :class:`drivers.canerror.BusErrorFrame`


class DriveEvents:
    """Heartbeat consumer and producer timing, EMCY and NMT state of ``drives``.

    :param clock: seconds (``time.monotonic`` or, in lockstep, the simulated time).
    :param master_heartbeat_ms: the producer period of the master's heartbeat.
    """

    _NO_EVENTS: tuple = ()

    def __init__(self, drives: Sequence[DriveSettings], clock: Callable[[], float],
                 master_heartbeat_ms: int):
        self.drives = tuple(drives)
        self.n = n = len(drives)
        self.clock = clock
        self._hb_period = master_heartbeat_ms * 1e-3
        self._hb_next = 0.0
        self._hb_timeout = [d.heartbeat_timeout_ms * 1e-3 for d in drives]
        self._hb_deadline = [float("inf")] * n
        self._hb_lost = [False] * n
        #: the earliest heartbeat deadline of a drive not yet lost (one comparison per cycle)
        self._watch_until = float("inf")
        self.nmt_state = ["UNKNOWN"] * n
        self.booted = [False] * n
        #: a drive whose boot-up came while the master ran (reset: re-commissioned before enabling)
        self.rebooted = [False] * n
        self.started = False
        self._events: list[DriveEvent] = []

    # ------------------------------------------------------------------ producer
    def heartbeat_due(self, now: float) -> bool:
        """True (and the next one scheduled) when the master's heartbeat is due at ``now``."""
        if now < self._hb_next:
            return False
        self._hb_next = max(self._hb_next + self._hb_period, now)
        return True

    # ------------------------------------------------------------------ lifecycle
    def expect_boot(self) -> None:
        """Forget earlier boot-ups (before an NMT reset node)."""
        self.booted = [False] * self.n

    def stop(self) -> None:
        self.started = False

    def arm(self) -> None:
        """Every drive OPERATIONAL, heartbeat timeouts counted from now, producer due now."""
        now = self.clock()
        for i in range(self.n):
            self._hb_deadline[i] = now + self._hb_timeout[i]
            self._hb_lost[i] = False
            self.nmt_state[i] = "OPERATIONAL"
        self._rewatch()
        self._hb_next = now
        self.started = True

    def rearm(self, i: int) -> None:
        """Drive ``i`` re-commissioned and OPERATIONAL again: its heartbeat watched from now."""
        self._hb_deadline[i] = self.clock() + self._hb_timeout[i]
        self._hb_lost[i] = False
        self.rebooted[i] = False
        self.nmt_state[i] = "OPERATIONAL"
        self._rewatch()

    # ------------------------------------------------------------------ consumer
    def on_heartbeat(self, i: int, data) -> None:
        state = data[0] & 0x7F if data else 0
        now = self.clock()
        self._hb_deadline[i] = now + self._hb_timeout[i]
        name = NMT_STATES.get(state, f"0x{state:02X}")
        d = self.drives[i]
        if state == 0:
            self.booted[i] = True
            if self.started and not self.rebooted[i]:
                self.rebooted[i] = True
                self._events.append(DriveEvent("boot_up", i, d.node_id,
                                               f"drive {d.name} (node {d.node_id}) rebooted (boot-up message): "
                                               "back in PRE-OPERATIONAL with its own defaults; reset "
                                               "re-commissions it"))
        elif self.started and state != 0x05 and self.nmt_state[i] == "OPERATIONAL":
            self._events.append(DriveEvent("nmt_state", i, d.node_id,
                                           f"drive {d.name} (node {d.node_id}) left OPERATIONAL: {name}",
                                           data=bytes(data)))
        if self._hb_lost[i]:
            self._hb_lost[i] = False
        self._rewatch()
        self.nmt_state[i] = name

    def on_emcy(self, i: int, data) -> None:
        d = self.drives[i]
        raw = bytes(data).ljust(8, b"\0")
        code, register = struct.unpack_from("<HB", raw)
        kind = "emcy_reset" if code & 0xFF00 == 0 else "emcy"
        self._events.append(DriveEvent(kind, i, d.node_id,
                                       f"drive {d.name} (node {d.node_id}): EMCY 0x{code:04X} "
                                       f"({emcy_meaning(code, register)})",
                                       code=code, register=register, data=raw[3:8]))

    def _rewatch(self) -> None:
        self._watch_until = min((d for d, lost in zip(self._hb_deadline, self._hb_lost) if not lost),
                                default=float("inf"))

    def overdue(self) -> bool:
        """A drive's heartbeat deadline has passed (its heartbeat may still be waiting on the bus)."""
        return self.started and self.clock() > self._watch_until

    def poll(self) -> Sequence[DriveEvent]:
        """Heartbeat timeouts and EMCYs since the last call (an empty tuple in the common case)."""
        if self.started and self.clock() > self._watch_until:
            now = self.clock()
            for i in range(self.n):
                if now > self._hb_deadline[i] and not self._hb_lost[i]:
                    self._hb_lost[i] = True
                    d = self.drives[i]
                    self._events.append(DriveEvent(
                        "heartbeat_lost", i, d.node_id,
                        f"drive {d.name} (node {d.node_id}): no heartbeat for "
                        f"{now - self._hb_deadline[i] + self._hb_timeout[i]:.3f} s "
                        f"(timeout {self._hb_timeout[i]:.3f} s)"))
            self._rewatch()
        if not self._events:
            return self._NO_EVENTS
        events, self._events = self._events, []
        return events
