"""The states, events and faults part of :class:`arrowd.loop.cycle.Cycle`: an event queued for
the supervisor (``Cycle.events``), a state change (the controllers' adaptation frozen while a fault
is latched), and a fault latched with its reaction (a controlled stop where the drives still work,
else their quick stop).

:class:`Transitions` is a mixin: ``Cycle`` is the one object the rest of the code uses, and the
attributes these methods read (``state``, ``events``, ``reference``, ``hw``, ...) are its own.
"""

from __future__ import annotations

import logging

from arrowd.hardware import DriveRequest
from arrowd.loop.messages import Event
from arrowd.safety import Fault
from arrowd.states import (
    LATCHED,
    DaemonState as S,
    EventTopic,
    FaultKind,
    FaultReaction,
    ReferenceMode,
)
from arrowd.trajectory.ring import ReferenceUnderrun

log = logging.getLogger("arrowd.loop.cycle")     # the cycle's log: one logger for its parts


class Transitions:
    """States, events and faults of :class:`arrowd.loop.cycle.Cycle` (see the module's text)."""

    def emit(self, topic: EventTopic, payload: dict) -> None:
        self.events.append(Event(topic, payload))

    def set_state(self, state: S) -> None:
        if state != self.state:
            old = self.state
            self.state = state
            if (state in LATCHED) != (old in LATCHED):
                # no adaptation in a fault (the controlled stop, the hold after it): what the
                # robot does then is no information about its masses
                for ctrl in self.controllers.values():
                    ctrl.freeze(state in LATCHED)
            self.emit(EventTopic.STATE, {"state": str(state), "previous": str(old)})
            log.info("state %s -> %s", old, state)

    @staticmethod
    def fault_of(kind: FaultKind, message: str, drive: int | None = None, values: dict | None = None) -> Fault:
        return Fault(kind, message, drive, values or {})

    def enter_fault(self, fault: Fault) -> None:
        """Latch ``fault`` and react: a controlled stop where the drives still work (decelerate a
        trajectory along its path, hold a homing where it is), else the drives' quick stop."""
        if self.state in LATCHED:
            return
        self.fault = fault
        log.error("fault %s: %s", fault.kind, fault.message)
        self.emit(EventTopic.FAULT, dict(fault.as_dict(), row_index=self.publisher.row_index(self.cycles)))
        ref = self.reference
        controlled = fault.reaction is FaultReaction.CONTROLLED_STOP
        if controlled and self.hw.request is DriveRequest.ENABLED and ref.active:
            try:
                if ref.mode is ReferenceMode.TRAJECTORY:
                    ref.stop()
                elif ref.mode is ReferenceMode.HOMING:
                    ref.hold_joints()
                # hold and stopping go on as they are
            except ReferenceUnderrun as exc:  # the path to stop along is gone: the drives stop
                log.error("no path for the controlled stop (%s): quick stop", exc)
                controlled = False
        if not (controlled and self.hw.request is DriveRequest.ENABLED and ref.active):
            self.hw.quick_stop()
            ref.clear()
        self.set_state(S.FAULT)
