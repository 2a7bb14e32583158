"""Boot and SDO configuration of the drives, outside the cycle (blocking).

:func:`configuration` lists every object written to a drive (pure: settings in, objects out);
:class:`Configurator` boots the drives (NMT reset node, wait for every boot-up, check the device
type, the identity 0x1018 and the supported modes 0x6502) and writes each configuration, reading
every value back and logging it, then the drive's vendor parameters (:mod:`drivers.commissioning`).
It talks to the bus through a :class:`Link` (the master): NMT commands, draining and waiting for
frames.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path
from typing import Protocol, Sequence

from canopen.objectdictionary import ObjectDictionary

from drivers.commissioning import (
    apply_parameters,
    check_cst_supported,
    check_identity,
    parameters_od,
    write_verified,
)
from drivers.errors import DriveError, DriveTimeoutError
from drivers.events import DriveEvents
from drivers.sdo import SdoAccess
from drivers.settings import ABORT_CONNECTION, PDO_OBJECTS, DriveSettings, NetworkSettings

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
MODE_HOMING, MODE_CST = 6, 10

log = logging.getLogger(__name__)


class Link(Protocol):
    def nmt(self, command: int, drive: int | None = None) -> None: ...
    def _drain(self) -> int: ...
    def _wait_drive(self, i: int, timeout: float) -> None: ...


def configuration(d: DriveSettings, net: NetworkSettings, od: ObjectDictionary) -> list[tuple[int, int, int, str]]:
    """(index, subindex, value, what) of every object written to drive ``d``, in order (PDOs
    absent from the EDS are skipped)."""
    cfg: list[tuple[int, int, int, str]] = [(0x6060, 0, MODE_CST, "modes of operation: CST")]
    for base_comm, base_map, pdos, cob in ((0x1400, 0x1600, d.rpdos, d.rpdo_cob_id),
                                           (0x1800, 0x1A00, d.tpdos, d.tpdo_cob_id)):
        by_number = {p.number: p for p in pdos}
        for number in range(1, 5):
            comm = base_comm + number - 1
            if comm not in od:
                continue
            cfg.append((comm, 1, cob(number) | 0x80000000, f"PDO {number} off while mapping"))
            p = by_number.get(number)
            if p is None:
                continue
            cfg.append((comm, 2, p.every, "transmission type (synchronous)"))
            cfg.append((base_map + number - 1, 0, 0, "mapping: clear"))
            for k, obj in enumerate(p.objects, start=1):
                bits = 8 * struct.calcsize("<" + PDO_OBJECTS[obj][0])
                cfg.append((base_map + number - 1, k, obj << 16 | bits, f"mapping: {PDO_OBJECTS[obj][1]}"))
            cfg.append((base_map + number - 1, 0, len(p.objects), "mapping: count"))
            cfg.append((comm, 1, cob(number), "PDO on"))
    lo, hi = sorted((d.counts(d.position_limits_m[0]), d.counts(d.position_limits_m[1])))
    cfg += [
        (0x1005, 0, 0x80, "SYNC COB-ID"),
        (0x1006, 0, net.period_us, "communication cycle period (us)"),
        (0x1017, 0, d.heartbeat_ms, "producer heartbeat (ms)"),
        (0x1016, 1, net.master_node_id << 16 | d.master_timeout_ms, "consumer heartbeat of the master"),
        (0x6007, 0, ABORT_CONNECTION[d.abort_connection], "abort connection option"),
        (0x607D, 1, lo, "software position limit min (counts)"),
        (0x607D, 2, hi, "software position limit max (counts)"),
        (0x6076, 0, int(round(d.rated_force_n * 1000)), "rated force (mN)"),
        (0x6072, 0, d.max_torque_permille, "max force (per mille of rated)"),
        (0x6085, 0, abs(d.counts(d.quick_stop_decel_m_s2)), "quick stop deceleration (counts/s^2)"),
        (0x605A, 0, d.quick_stop_option, "quick stop option"),
        (0x6065, 0, abs(d.counts(d.following_error_window_m)), "following error window (counts)"),
        (0x6098, 0, d.homing_method, "homing method"),
        (0x6099, 1, abs(d.counts(d.homing_speeds_m_s[0])), "homing speed, switch (counts/s)"),
        (0x6099, 2, abs(d.counts(d.homing_speeds_m_s[1])), "homing speed, zero (counts/s)"),
        (0x609A, 0, abs(d.counts(d.homing_accel_m_s2)), "homing acceleration (counts/s^2)"),
        (0x607C, 0, d.counts(d.home_offset_m), "home offset (counts)"),
    ]
    return cfg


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

    def boot(self, reset: bool, timeout_s: float) -> None:
        """NMT reset node and wait ``timeout_s`` for every boot-up (``reset=False``: NMT
        pre-operational), then check every drive's device type (0x1000) by SDO.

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
            deadline = time.monotonic() + timeout_s
            while not all(ev.booted):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    silent = [f"{d.name} (node {d.node_id})" for d, b in zip(self.drives, ev.booted) if not b]
                    raise DriveTimeoutError(None, f"no boot-up within {timeout_s:g} s after "
                                            f"NMT reset node from {', '.join(silent)}", state="BOOT-UP")
                self.link._wait_drive(ev.booted.index(False), remaining)
        for i, d in enumerate(self.drives):
            device_type = int(self.sdo[i].read(0x1000))
            if device_type & 0xFFFF != 402:
                raise DriveError(d.node_id, f"device type 0x{device_type:08X} is not a CiA 402 drive")
            check_identity(self.sdo[i], d)
            check_cst_supported(self.sdo[i], d)
            ev.nmt_state[i] = "PRE-OPERATIONAL"

    def configure(self, i: int) -> None:
        """Write drive ``i``'s configuration by SDO and read every value back, then its vendor
        parameters (``drives.*.dcf``, :func:`drivers.commissioning.apply_parameters`); each write
        is logged at INFO.

        :raises SdoAbortError: naming the drive, the object and the abort code's meaning.
        :raises ConfigurationMismatchError: when a value read back differs.
        """
        sdo = self.sdo[i]
        own = self.configuration(i)
        for index, sub, value, _what in own:
            write_verified(sdo, index, sub, value)
        d = self.drives[i]
        if d.dcf is not None:
            params = parameters_od(d.dcf, self.eds, d.node_id)
            written = apply_parameters(sdo, params, Path(d.dcf).name, [(i_, s_, v) for i_, s_, v, _ in own])
            log.info("node %d: %d vendor parameters from %s applied", d.node_id, len(written), d.dcf)
