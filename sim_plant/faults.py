"""Faults injected by the soft plant: ``plant.faults`` in the configuration, or
:meth:`sim_plant.plant.SimPlant.add_fault` from a test.

A fault is ``{at: SECONDS, drive: 1..6, kind: NAME, ...}`` (:class:`sim_plant.config.PlantFault`,
validated by :func:`sim_plant.config.parse_fault`); ``at`` is plant time from the first SYNC (the
SYNC count divided by the rate, so the daemon's cycle count divided by its rate), ``at: 0`` holds
from power-on.  :class:`FaultInjector` applies each one at its SYNC, before the drives answer it:

==================  ================================================================================
``emcy``            the drive goes to FAULT and sends its EMCY (``code``, default 0x1000)
``heartbeat_stop``  the drive's heartbeat producer stops (its PDOs go on)
``tpdo_drop``       the drive's TPDOs of the next ``count`` SYNCs are not sent, or each SYNC's with
                    probability ``rate`` (seeded by the drive's number)
``position_freeze`` the drive's encoder reads the value it had at ``at`` from then on
``encoder_jump``    the drive's encoder reading jumps by ``metres`` (a miscount)
``sdo_silent``      SDO requests to the drive go unanswered (after its first ``count`` answers, when
                    given: a start held inside the drives' configuration)
``bus_off``         every frame of the drive's bus is lost, both ways
``blocked``         the carriage jams where it is (a stop holding up to ``force_n``, default 1e5 N)
``payload``         ``kg`` added to the platform
``home_switch_dead`` the drive's home switch never rises
``reboot``          the drive resets itself, as after a power glitch: its boot-up message, back in
                    PRE-OPERATIONAL with the values of its own boot (its PDOs unconfigured)
``powered_off``     the drive is off: it sends and answers nothing (no boot-up, no SDO, no
                    heartbeat) until the file ``until_file`` exists (never without one), then it
                    powers on (its boot-up message); ``at: 0``: a drive powered on late, which a
                    test powers on by creating the file (a state, not a time)
==================  ================================================================================

The daemon's own death is not a fault of the plant: :meth:`SimPlant.run_alone` advances a lockstep
plant without its master, so the drives' watch of the master's heartbeat (0x1016) and their abort
connection option (0x6007) decide what the carriages do.
"""

from __future__ import annotations

import random

from arrowd.config.reader import Section
from sim_plant.config import FAULT_KINDS, PlantFault, parse_fault

__all__ = ["FAULT_KINDS", "FaultInjector", "PlantFault", "make_fault"]


def make_fault(kind: str, drive: int = 0, at: float = 0.0, **extra) -> PlantFault:
    """A fault from keyword arguments, checked as a ``plant.faults`` entry is (errors name the key)."""
    entry = {"kind": kind, "at": at, **extra}
    if drive or kind != "payload":
        entry["drive"] = drive
    return parse_fault(Section(entry, "fault", "add_fault"))


class FaultInjector:
    """The faults of one :class:`sim_plant.plant.SimPlant`, applied in time order at their SYNC.

    ``plant`` is the plant that owns this injector (its drives, dynamics, ``bus_off``, ``jam``);
    it is not imported here, so that the plant can import this module.
    """

    def __init__(self, plant, faults=()):
        self.plant = plant
        self.dt = plant.dynamics.dt
        self._pending: list[tuple[int, PlantFault]] = []
        #: (SYNC index, fault) of every fault applied so far
        self.applied: list[tuple[int, PlantFault]] = []
        for f in faults:
            self.schedule(f)

    @property
    def next_sync(self) -> float:
        """SYNC index of the next fault due (inf: none)."""
        return self._pending[0][0] if self._pending else float("inf")

    def schedule(self, fault: PlantFault, sync_index: int | None = None) -> None:
        n = self.plant.n
        if fault.kind != "payload" and not 1 <= fault.drive <= n:
            raise ValueError(f"fault {fault.kind!r}: drive {fault.drive} is not one of the plant's 1..{n}")
        k = int(round(fault.at_s / self.dt)) if sync_index is None else int(sync_index)
        self._pending.append((k, fault))
        self._pending.sort(key=lambda e: e[0])

    def apply_due(self, sync_index: float) -> None:
        """Apply every fault due at or before SYNC ``sync_index`` (``inf``: those of power-on are
        applied by :meth:`apply_power_on`)."""
        while self._pending and self._pending[0][0] <= sync_index:
            k, f = self._pending.pop(0)
            self._apply(f)
            self.applied.append((k, f))

    def apply_power_on(self) -> None:
        """The faults with ``at: 0`` hold from power-on (before any SYNC: SDO, boot-up)."""
        self.apply_due(0)

    # ------------------------------------------------------------------ the kinds
    def _apply(self, f: PlantFault) -> None:
        p = self.plant
        kind = f.kind
        if kind == "payload":
            p.dynamics.add_payload(f.kg)
            return
        i = f.drive - 1
        d = p.drives[i]
        if kind == "emcy":
            d.inject_emcy(f.code)
        elif kind == "heartbeat_stop":
            d.heartbeat_silent = True
        elif kind == "tpdo_drop":
            if f.count:
                d.drop_tpdos(count=f.count)
            else:
                d.drop_tpdos(rate=f.rate, rng=random.Random(1000 + f.drive))
        elif kind == "position_freeze":
            d.freeze_position()
        elif kind == "encoder_jump":
            d.jump_position(f.metres)
        elif kind == "sdo_silent":
            d.silence_sdo(f.count)
        elif kind == "bus_off":
            p.bus_off(p.port_of(i))
        elif kind == "blocked":
            p.jam(i, f.force_n)
        elif kind == "home_switch_dead":
            d.switch_dead = True
        elif kind == "reboot":                           # what an NMT reset node does, unasked
            d.on_nmt(bytes([0x81, d.node_id]), p.dynamics.t)
        elif kind == "powered_off":
            p.power_off(i, f.until_file)
        else:                                            # FAULT_KINDS and this table differ
            raise AssertionError(f"fault kind {kind!r} has no injection")
