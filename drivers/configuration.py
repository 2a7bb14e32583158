"""Boot and SDO configuration of the drives, outside the cycle (blocking).

:func:`configuration` lists every object written to a drive (pure: settings in, objects out);
:class:`Configurator` boots the drives (NMT reset node, wait for every boot-up, awaiting drives
powered on late as long as the settings say; check the device type, the identity 0x1018 and the
supported modes 0x6502) and writes each configuration, reading every value back and logging it,
then the drive's vendor parameters (:mod:`drivers.commissioning`).
It talks to the bus through a :class:`Link` (the master): NMT commands, draining and waiting for
frames.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

from canopen.objectdictionary import ObjectDictionary

from drivers.commissioning import (
    apply_parameters,
    check_cst_supported,
    check_identity,
    check_position_factor,
    compare_read_only,
    parameters_od,
    write_verified,
)
from drivers.errors import CommissioningError, DriveError, DriveTimeoutError
from drivers.events import DriveEvents
from drivers.sdo import SdoAccess, od_entry
from drivers.settings import ABORT_CONNECTION, DriveSettings, NetworkSettings, mapping_entry

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
MODE_HOMING, MODE_CST = 6, 10

log = logging.getLogger(__name__)


class Link(Protocol):
    AWAIT_SLICE_S: float            #: longest single wait on the bus while drives are awaited

    def nmt(self, command: int, drive: int | None = None) -> None: ...
    def _drain(self) -> int: ...
    def _wait_drive(self, i: int, timeout: float, slice_s: float | None = None) -> None: ...


@dataclass(frozen=True)
class Entry:
    """One object the master configures on a drive."""

    index: int
    subindex: int
    value: int
    what: str
    key: str | None = None          #: the drive's configuration key the value comes from
    optional: bool = False          #: skipped when the drive's EDS lacks the object


#: the homing objects: written only with a ``homing_method`` (arrowd's coordinated homing never
#: runs the drive's own homing mode; ``homing_method: null`` leaves them out)
HOMING_OBJECTS = (0x6098, 0x6099, 0x609A, 0x607C)
#: 0x607E polarity: bit 7 position, bit 6 velocity (the force follows the velocity's sign)
POLARITY_VALUES = {"normal": 0x00, "inverted": 0xC0}


def entries(d: DriveSettings, net: NetworkSettings, od: ObjectDictionary) -> list[Entry]:
    """Every object the master configures on drive ``d``, in order (the PDOs' communication
    objects absent from the EDS are skipped)."""
    cfg = [Entry(0x6060, 0, MODE_CST, "modes of operation: CST")]
    for base_comm, base_map, pdos, cob in ((0x1400, 0x1600, d.rpdos, d.rpdo_cob_id),
                                           (0x1800, 0x1A00, d.tpdos, d.tpdo_cob_id)):
        by_number = {p.number: p for p in pdos}
        for number in range(1, 5):
            comm = base_comm + number - 1
            if comm not in od:
                continue
            key = "rpdos" if base_comm == 0x1400 else "tpdos"
            cfg.append(Entry(comm, 1, cob(number) | 0x80000000, f"PDO {number} off while mapping", key))
            p = by_number.get(number)
            if p is None:
                continue
            cfg.append(Entry(comm, 2, p.every, "transmission type (synchronous)", key))
            cfg.append(Entry(base_map + number - 1, 0, 0, "mapping: clear", key))
            for k, obj in enumerate(p.objects, start=1):
                bits = 8 * struct.calcsize("<" + p.code(obj))
                cfg.append(Entry(base_map + number - 1, k, mapping_entry(obj, bits),
                                 f"mapping: {p.object_name(obj)}", key))
            cfg.append(Entry(base_map + number - 1, 0, len(p.objects), "mapping: count", key))
            cfg.append(Entry(comm, 1, cob(number), "PDO on", key))
    lo, hi = sorted((d.counts(d.position_limits_m[0]), d.counts(d.position_limits_m[1])))
    cfg += [
        Entry(0x1005, 0, 0x80, "SYNC COB-ID", optional=True),
        Entry(0x1006, 0, net.period_us, "communication cycle period (us)", optional=True),
        Entry(0x1017, 0, d.heartbeat_ms, "producer heartbeat (ms)", "heartbeat_ms"),
        Entry(0x1016, 1, net.master_node_id << 16 | d.master_timeout_ms, "consumer heartbeat of the master",
              "master_timeout_ms"),
        Entry(0x6007, 0, ABORT_CONNECTION[d.abort_connection], "abort connection option", "abort_connection"),
        Entry(0x607D, 1, lo, "software position limit min (counts)", "position_limits_m"),
        Entry(0x607D, 2, hi, "software position limit max (counts)", "position_limits_m"),
        Entry(0x6076, 0, int(round(d.rated_force_n * 1000)), "rated force (mN)", "rated_force_n"),
        Entry(0x6072, 0, d.max_torque_permille, "max force (per mille of rated)", "max_force_n"),
        Entry(0x6085, 0, abs(d.counts(d.quick_stop_decel_m_s2)), "quick stop deceleration (counts/s^2)",
              "quick_stop_decel_m_s2"),
        Entry(0x605A, 0, d.quick_stop_option, "quick stop option", "quick_stop_option"),
        Entry(0x6065, 0, abs(d.counts(d.following_error_window_m)), "following error window (counts)",
              "following_error_window_m"),
    ]
    if d.homing_method is not None:
        cfg += [
            Entry(0x6098, 0, d.homing_method, "homing method", "homing_method"),
            Entry(0x6099, 1, abs(d.counts(d.homing_speeds_m_s[0])), "homing speed, switch (counts/s)",
                  "homing_speeds_m_s"),
            Entry(0x6099, 2, abs(d.counts(d.homing_speeds_m_s[1])), "homing speed, zero (counts/s)",
                  "homing_speeds_m_s"),
            Entry(0x609A, 0, abs(d.counts(d.homing_accel_m_s2)), "homing acceleration (counts/s^2)",
                  "homing_accel_m_s2"),
            Entry(0x607C, 0, d.counts(d.home_offset_m), "home offset (counts)", "home_offset_m"),
        ]
    if d.polarity is not None:            # a drive without 0x607E: the conversion's sign instead
        cfg.append(Entry(0x607E, 0, POLARITY_VALUES[d.polarity], f"polarity: {d.polarity}", "polarity",
                         optional=True))
    return cfg


@dataclass
class Plan:
    """What the master does with each of a drive's objects: its EDS's access type decides."""

    write: list[Entry] = field(default_factory=list)     #: writable: written and read back
    compare: list[Entry] = field(default_factory=list)   #: read-only or constant: read and compared
    problems: list[str] = field(default_factory=list)    #: one line each (no node prefix)


def plan(d: DriveSettings, net: NetworkSettings, od: ObjectDictionary, eds_name: str = "") -> Plan:
    """Sort drive ``d``'s :func:`entries` by the EDS ``od``: writable objects are written, read-only
    (or constant) ones compared with the configuration, an object the drive lacks skipped when
    optional, else a problem naming the key that needs it (pure: no I/O)."""
    out = Plan()
    eds = f" ({eds_name})" if eds_name else ""
    for e in entries(d, net, od):
        var = od_entry(od, e.index, e.subindex)
        if var is None:
            if not e.optional:
                needs = f"; {e.key} of {d.name} needs it" if e.key else ", arrowd needs it"
                if e.key in ("homing_method", "homing_speeds_m_s", "homing_accel_m_s2", "home_offset_m"):
                    needs += " (homing_method: null leaves out " + ", ".join(
                        f"0x{i:04X}" for i in HOMING_OBJECTS) + ")"
                out.problems.append(f"0x{e.index:04X}:{e.subindex:02X} ({e.what}) is not in the drive's "
                                    f"EDS{eds}{needs}")
        elif var.writable:
            out.write.append(e)
        elif var.readable:                 # compared once, with the value it must end at (a fixed
            out.compare = [c for c in out.compare if (c.index, c.subindex) != (e.index, e.subindex)]
            out.compare.append(e)          # PDO mapping is never cleared and re-counted on the way)
        else:
            out.problems.append(f"0x{e.index:04X}:{e.subindex:02X} ({var.name}) is neither readable nor "
                                f"writable in the drive's EDS{eds}")
    return out


def configuration(d: DriveSettings, net: NetworkSettings, od: ObjectDictionary) -> list[tuple[int, int, int, str]]:
    """(index, subindex, value, what) of every object written to drive ``d``, in order (PDOs
    absent from the EDS, optional objects it lacks and its read-only objects are not written)."""
    return [(e.index, e.subindex, e.value, e.what) for e in plan(d, net, od).write]


class Configurator:
    """Boot and configure ``net.drives`` through ``link``, ``sdo`` (one per drive) and ``events``."""

    def __init__(self, net: NetworkSettings, od: Sequence[ObjectDictionary], sdo: Sequence[SdoAccess],
                 events: DriveEvents, link: Link, eds: str | None = None):
        self.net = net
        self.eds = eds or net.eds      #: the drives' EDS file (a parameter list is read against it)
        self.drives = net.drives
        self.od = od
        self.sdo = sdo
        self.events = events
        self.link = link

    def configuration(self, i: int) -> list[tuple[int, int, int, str]]:
        return configuration(self.drives[i], self.net, self.od[i])

    def plan(self, i: int) -> Plan:
        return plan(self.drives[i], self.net, self.od[i], Path(self.eds).name if self.eds else "")

    def boot(self, reset: bool, timeout_s: float, wait_s: float | None = 0.0,
             on_awaiting: Callable[[list[dict]], None] | None = None) -> None:
        """NMT reset node and wait ``timeout_s`` for every boot-up (``reset=False``: NMT
        pre-operational), then check every drive's device type (0x1000) by SDO.

        Drives still silent after ``timeout_s`` are awaited (a cabinet powered after the PC) until
        ``wait_s`` from the reset (None: indefinitely; 0 or less than ``timeout_s``: no longer):
        logged once and reported to ``on_awaiting`` as ``[{"name", "node", "bus"}, ...]``, again
        at each boot-up, ``[]`` once every drive has booted.  The wait blocks on the bus in slices
        of ``Link.AWAIT_SLICE_S`` (a powered-on drive's boot-up wakes it).

        :raises DriveTimeoutError: naming the drives that did not boot.
        :raises DriveError: a drive that is not a CiA 402 device.
        """
        ev = self.events
        ev.stop()
        if not reset:
            self.link.nmt(NMT_PRE_OPERATIONAL)
        else:
            self.link._drain()                  # boot-ups from before the reset do not count
            ev.expect_boot()
            self.link.nmt(NMT_RESET_NODE)
            start = time.monotonic()
            booted_by = start + timeout_s       # the powered drives' boot-ups are in by then
            total_s = math.inf if wait_s is None else max(timeout_s, wait_s)
            awaited: list[int] | None = None
            while not all(ev.booted):
                now = time.monotonic()
                silent = [i for i, b in enumerate(ev.booted) if not b]
                if now >= start + total_s:
                    names = ", ".join(f"{self.drives[i].name} (node {self.drives[i].node_id})" for i in silent)
                    why = " (buses.boot_wait_s)" if total_s > timeout_s else ""
                    raise DriveTimeoutError(None, f"no boot-up within {total_s:g} s after NMT reset node "
                                            f"from {names}{why}", state="BOOT-UP")
                if now < booted_by:
                    self.link._wait_drive(silent[0], booted_by - now)
                    continue
                if silent != awaited:
                    awaited = silent
                    self._report_awaiting(silent, wait_s, on_awaiting)
                self.link._wait_drive(silent[0], min(start + total_s - now, self.link.AWAIT_SLICE_S),
                                      self.link.AWAIT_SLICE_S)
            if awaited:
                log.info("every drive has booted")
                if on_awaiting is not None:
                    on_awaiting([])
        for i in range(len(self.drives)):
            self.check_drive(i)
            ev.nmt_state[i] = "PRE-OPERATIONAL"

    def _report_awaiting(self, silent: list[int], wait_s: float | None,
                         on_awaiting: Callable[[list[dict]], None] | None) -> None:
        drives = [{"name": self.drives[i].name, "node": self.drives[i].node_id, "bus": self.drives[i].bus}
                  for i in silent]
        how = "indefinitely" if wait_s is None else f"for {wait_s:g} s from the reset"
        log.warning("awaiting the boot-up of %s (buses.boot_wait_s: %s)",
                    ", ".join(f"{d['name']} (node {d['node']} on bus {d['bus']})" for d in drives), how)
        if on_awaiting is not None:
            on_awaiting(drives)

    def check_drive(self, i: int) -> None:
        """Drive ``i``'s device type (0x1000), identity (0x1018) and supported modes (0x6502).

        :raises DriveError: a drive that is not a CiA 402 device; CommissioningError: another
            identity, or no cyclic synchronous torque.
        """
        d = self.drives[i]
        device_type = int(self.sdo[i].read(0x1000))
        if device_type & 0xFFFF != 402:
            raise DriveError(d.node_id, f"device type 0x{device_type:08X} is not a CiA 402 drive")
        check_identity(self.sdo[i], d)
        check_cst_supported(self.sdo[i], d)

    def configure(self, i: int) -> None:
        """Configure drive ``i`` by its EDS (:func:`plan`): first every read-only object read and
        compared with the configuration (and the position factor, when the EDS has it), so that a
        mismatch stops before anything is written; then each writable object written by SDO and
        read back, then the vendor parameters (``drives.*.dcf``,
        :func:`drivers.commissioning.apply_parameters`); each write is logged at INFO.

        :raises CommissioningError: an object the configuration needs that the drive lacks, or a
            read-only object (or the position factor) that differs from the configuration.
        :raises SdoAbortError: naming the drive, the object, the value and the abort code's meaning.
        :raises ConfigurationMismatchError: when a value read back differs.
        """
        sdo = self.sdo[i]
        d = self.drives[i]
        p = self.plan(i)
        if p.problems:
            raise CommissioningError(d.node_id, p.problems[0])
        for e in p.compare:
            compare_read_only(sdo, d, e.index, e.subindex, e.value, e.key)
        check_position_factor(sdo, d)
        for e in p.write:
            write_verified(sdo, e.index, e.subindex, e.value)
        if d.dcf is not None:
            params = parameters_od(d.dcf, self.eds, d.node_id)
            own = [(e.index, e.subindex, e.value) for e in p.write + p.compare]
            written = apply_parameters(sdo, params, Path(d.dcf).name, own)
            log.info("node %d: %d vendor parameters from %s applied", d.node_id, len(written), d.dcf)

    def restore(self) -> None:
        """NMT reset node to every drive, not waiting for the boot-ups: after a start-up that
        stopped half-way, each drive returns to what it holds after its own boot (arrowd never
        stores a configuration, 0x1010), the bus as the daemon found it."""
        log.info("the drives' start stopped half-way: NMT reset node to every drive (each back "
                 "in PRE-OPERATIONAL with the values of its own boot)")
        self.events.stop()
        self.link.nmt(NMT_RESET_NODE)
