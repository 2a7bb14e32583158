"""The CiA 402 drives as the cycle's :class:`~arrowd.hardware.Hardware`, through ``drivers.Master``.

Below this line the cycle's power requests become controlwords: one table per
:class:`~arrowd.hardware.DriveRequest`, indexed by statusword & 0x7F and built once from
``drivers.cia402.transition``; the statuswords become the feedback's ``enabled`` and ``faulted``
flags.  A drive in FAULT stays there (disable voltage) until ``reset_faults``, whose table sends the
fault-reset edge to the faulted drives; once none is faulted the request falls back to DISABLED.
When a statusword turns to FAULT the drive's error code (0x603F) and error register (0x1001) are
read without blocking (``Master.inquire_fault``): logged, and a ``drive_fault`` event with both.

The SYNC goes out at the end of :meth:`CanopenHardware.write`, right after the RPDOs: the drives
apply those commands at that SYNC, latch their feedback and answer while the cycle sleeps, and the
next cycle's :meth:`~CanopenHardware.read` finds the TPDOs already in (docs/CONVENTIONS.md: still one
period from measurement to force).  The cycle never waits for the bus's round trip.

With ``loop.soft_plant: in_process`` the simulated robot runs in the same thread, at the far end
of the bus (built by the package registered for that soft plant, :mod:`arrowd.plugins`: the
daemon never imports ``sim_plant``; the cycle requests the plant adds, ``inject``, exist only with
it): in lockstep the cycle lets it handle its pending frames before it reads the feedback, so
every frame still crosses the bus and the run is deterministic.  A configured ``virtual`` bus becomes the two ends of a :func:`drivers.pairbus.memory_bus_pair`
(SocketCAN frames copied between two rings in memory, no system call: the master's raw, batched
path, as on a cell); a ``udp_can`` bus is opened by each side, and so is a ``socketcan`` bus (vcan).

Bus faults: a bus that fails while the cycle runs (a socket error, e.g. the link set down) and an
error frame of severity ``fault`` (bus-off, error passive, a controller problem:
:mod:`drivers.canerror`) become a ``bus_error`` event naming the bus; warnings (error counters past
the warning level, protocol errors) are logged.  A bus that fails stops being written to until a
send succeeds again, so the cycle goes on (and latches the fault) instead of raising.

Lockstep across processes (``loop.pacing: lockstep`` with the plant in its own process): the
master's heartbeat producer and consumer count plant time, SYNCs sent times the period, so that
every supervision timeout is a number of cycles however slow the machine.
"""

from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np

from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from arrowd.hardware import DriveRequest, Feedback, Hardware, HardwareEvent
from arrowd.plugins import soft_plant_builder
from arrowd.states import FaultKind
from drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    State,
    decode_statusword,
    transition,
)
from drivers.errors import BusError, CanopenError
from drivers.master import Master
from drivers.pairbus import memory_bus_pair

log = logging.getLogger(__name__)


def pair_buses(net) -> tuple[dict, dict]:
    """(master's, plant's) bus per bus name: the two ends of a
    :func:`drivers.pairbus.memory_bus_pair` (SocketCAN frames in memory, for the one thread that
    runs the cycle and the plant: the master's raw, batched path and the plant's)."""
    master, plant = {}, {}
    for b in net.buses:
        if net.drives_on(b.name):
            master[b.name], plant[b.name] = memory_bus_pair(b.channel, fd=True)
    return master, plant


def _controlword_table(target: State | None) -> tuple[int, ...]:
    """Controlword toward ``target`` for every value of statusword & 0x7F (``target`` None: the
    fault-reset table, the reset edge to faulted drives and shutdown to the others)."""
    out = []
    for v in range(0x80):
        state = decode_statusword(v)
        if target is None:
            out.append(CW_FAULT_RESET if state is State.FAULT else CW_SHUTDOWN)
        elif state is State.FAULT:
            out.append(CW_DISABLE_VOLTAGE)
        else:
            out.append(transition(state, target))
    return tuple(out)


#: DriveRequest -> controlword per statusword & 0x7F
CONTROLWORDS = {
    DriveRequest.OFF: _controlword_table(State.SWITCH_ON_DISABLED),
    DriveRequest.DISABLED: _controlword_table(State.READY_TO_SWITCH_ON),
    DriveRequest.ENABLED: _controlword_table(State.OPERATION_ENABLED),
    DriveRequest.QUICK_STOP: _controlword_table(State.QUICK_STOP_ACTIVE),
    DriveRequest.FAULT_RESET: _controlword_table(None),
}
#: statusword masks (CiA 402): operation enabled, fault
SW_ENABLED_MASK, SW_ENABLED = 0x6F, 0x27
SW_FAULT_MASK, SW_FAULT = 0x4F, 0x08

#: bus interfaces the in-process soft plant can share with the master
IN_PROCESS_INTERFACES = ("virtual", "udp_can", "socketcan")

#: drivers' event kinds -> arrowd fault kinds (None: not a fault)
EVENT_FAULTS = {"heartbeat_lost": FaultKind.HEARTBEAT_LOST, "emcy": FaultKind.EMCY,
                "boot_up": FaultKind.DRIVE_REBOOTED, "nmt_state": FaultKind.DRIVE_FAULT, "emcy_reset": None}


class CanopenHardware(Hardware):
    def __init__(self, master, plant=None, requests: dict | None = None):
        self.master = master
        self.plant = plant
        self._requests = dict(requests or {})   #: the soft plant's cycle requests (its test hooks)
        self.n = n = master.n
        self.request = DriveRequest.DISABLED
        self.feedback = fb = Feedback(n)
        raw = master.feedback                # overwritten in place by the master: shared, not copied
        fb.position_m, fb.home_switch, fb.extras = raw.position_m, raw.home_switch, raw.extras
        # fresh is copied: the SYNC at the end of the cycle clears the master's flags, and this
        # cycle's stay valid until the next read
        self._controlword = np.zeros(n, dtype=np.uint16)
        self._sws: list[int] = []            #: the statuswords of the last read (a list: compared whole)
        self._cw_request = self._cw_sws = None  # what the controlwords were last computed from
        self._events: deque = deque()
        self._failed_bus: str | None = None  #: the bus whose failure was reported (until a write works)
        self._plant_failed = False
        self._closed = False

    @classmethod
    def from_config(cls, cfg, model=None, *, seed: int | None = None) -> "CanopenHardware":
        """The drives of ``cfg``; with ``loop.soft_plant: in_process`` the soft plant too
        (``seed`` overrides ``plant.seed``)."""
        if cfg.sections.get("drives") is None:
            raise ConfigError(f"{cfg.source}: the daemon needs the buses and drives sections")
        net = network_settings(cfg)
        plant, requests = None, {}
        if cfg.loop.soft_plant != "none":
            build = soft_plant_builder(cfg)
            for b in net.buses:
                if b.interface not in IN_PROCESS_INTERFACES:
                    raise ConfigError(f"{cfg.source}: loop.soft_plant: {cfg.loop.soft_plant} needs "
                                      f"{' or '.join(IN_PROCESS_INTERFACES)} buses; bus {b.name!r} is "
                                      f"{b.interface!r}")
            lockstep = cfg.loop.pacing == "lockstep"
            virtual = all(b.interface == "virtual" for b in net.buses)
            # virtual buses become the in-process pair (the raw, batched path on both ends; in real
            # time too: python-can's virtual bus copies every message, too slow for the period); on
            # udp_can each side opens its own sockets (the raw path, as across processes)
            mbuses, pbuses = pair_buses(net) if virtual else ({}, {})
            try:
                plant, requests = build(cfg, lockstep=lockstep, buses=pbuses, seed=seed)
            except BaseException:
                for bus in list(mbuses.values()) + list(pbuses.values()):
                    bus.shutdown()
                raise
            try:
                master = Master(net, buses=mbuses, pump=plant.process_pending, clock=lambda: plant.t)
            except BaseException:
                plant.close()
                for bus in mbuses.values():
                    bus.shutdown()
                raise
        elif cfg.loop.pacing == "lockstep":      # the plant is another process: plant time
            holder: list = []
            period = 1.0 / net.cycle_rate_hz
            master = Master(net, clock=lambda: holder[0].codec.cycles * period)
            holder.append(master)
        else:
            master = Master(net)
        return cls(master, plant, requests)

    def open(self) -> None:
        if self.plant is not None:
            self.plant.start()
        self.master.on_awaiting = self.on_awaiting_drives
        self.master.start()
        self.master.send_sync()          # the first cycle reads the answer to this SYNC

    def begin_cycle(self) -> None:
        """In lockstep the plant in this thread answers the SYNC of the last :meth:`write` now
        (a plant whose bus failed, a receive or a send of its answers, answers nothing: the cycle
        sees the feedback missing)."""
        if self.plant is not None:
            try:
                self.plant.process_pending()
            except (OSError, BusError) as exc:
                if not self._plant_failed:
                    log.error("the in-process soft plant's bus failed: %s", exc)
                self._plant_failed = True

    def read(self, timeout_s: float) -> Feedback:
        """The TPDOs answering the SYNC sent at the end of the last cycle (normally in already;
        waiting at most ``timeout_s`` for the rest)."""
        try:
            raw = self.master.collect_feedback(time.monotonic() + timeout_s)
        except BusError as exc:
            self._bus_failed(exc)
            raw = self.master.feedback
            raw.fresh[:] = False
        fb = self.feedback
        fresh = fb.fresh
        fresh[:] = raw.fresh                         # (half of np.copyto's cost on six flags)
        sws = raw.statusword.tolist()
        if sws != self._sws:                         # the flags change only with a statusword
            self._sws = sws
            en, flt = fb.enabled, fb.faulted
            all_en, any_flt = True, False
            for i, s in enumerate(sws):                # six ints: cheaper than numpy temporaries
                e = s & SW_ENABLED_MASK == SW_ENABLED
                f = s & SW_FAULT_MASK == SW_FAULT
                if f and not flt[i]:                   # why: 0x603F and 0x1001, read without waiting
                    self.master.inquire_fault(i)
                en[i] = e
                flt[i] = f
                all_en &= e
                any_flt |= f
            fb.all_enabled = all_en
            fb.any_faulted = any_flt
        fb.all_fresh = False not in fresh.tolist()  # (a tenth of ndarray.all's)
        return fb

    def write(self, force_n) -> None:
        req = self.request
        if req is not self._cw_request or self._sws is not self._cw_sws:   # else the same words
            table = CONTROLWORDS[req]
            cw = self._controlword
            for i, s in enumerate(self._sws):
                cw[i] = table[s & 0x7F]
            if req is DriveRequest.FAULT_RESET and not self.feedback.any_faulted:
                self.request = DriveRequest.DISABLED
            self._cw_request, self._cw_sws = req, self._sws
        cw = self._controlword
        try:
            self.master.end_cycle(cw, force_n)       # RPDOs, then the SYNC they apply at
        except BusError as exc:
            self._bus_failed(exc)
            return
        self._failed_bus = None

    def _bus_failed(self, exc: BusError) -> None:
        """A bus error while cycling: one ``bus_error`` event per failure (not one per cycle)."""
        if self._failed_bus == exc.bus:
            return
        self._failed_bus = exc.bus
        log.error("%s", exc)
        self._events.append(HardwareEvent(FaultKind.BUS_ERROR, None, str(exc), {"bus": exc.bus}))

    def reset_faults(self) -> None:
        """The fault-reset edge to the faulted drives; first a drive that rebooted while running
        is re-commissioned (:meth:`drivers.master.Master.recommission`): until that succeeds it
        cannot be enabled (a failure is a ``drive_rebooted`` event again, naming why)."""
        for i in self.master.rebooted():
            d = self.master.drives[i]
            try:
                self.master.recommission(i)
                log.info("drive %s (node %d) re-commissioned after its reboot", d.name, d.node_id)
            except (CanopenError, OSError) as exc:
                self._events.append(HardwareEvent(
                    FaultKind.DRIVE_REBOOTED, i + 1, f"drive {d.name} (node {d.node_id}) rebooted and "
                    f"could not be re-commissioned: {exc}", {"node_id": d.node_id}))
        super().reset_faults()

    def drive_state(self, i: int) -> str:
        sw = int(self.master.feedback.statusword[i])
        return f"{decode_statusword(sw)} (statusword 0x{sw:04x})"

    def poll_events(self) -> HardwareEvent | None:
        if not self._events:
            for bev in self.master.poll_bus_events():
                if bev.severity == "fault":
                    self._events.append(HardwareEvent(FaultKind.BUS_ERROR, None, bev.message,
                                                      {"bus": bev.bus}))
                else:
                    log.warning("%s", bev.message)
            for ev in self.master.poll_events():
                kind = EVENT_FAULTS.get(ev.kind, FaultKind.DRIVE_FAULT)
                if kind is None:
                    continue
                values = {"node_id": ev.node_id}
                if ev.kind in ("emcy", "drive_fault"):
                    values.update(code=f"0x{ev.code:04x}", register=f"0x{ev.register:02x}")
                self._events.append(HardwareEvent(kind, ev.drive + 1, ev.message, values))
        return self._events.popleft() if self._events else None

    def extra_requests(self) -> dict:
        """The soft plant's cycle requests (``inject``); none on real drives."""
        return self._requests

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.master.close()
        finally:
            if self.plant is not None:
                self.plant.close()
