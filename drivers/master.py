"""The CANopen master of a set of CiA 402 drives on one or more buses.

Outside the cycle (blocking, SDO): :meth:`Master.start` boots (NMT reset node, wait for the boot-up),
configures every drive in PRE-OPERATIONAL (each object written and read back) and starts it.

In the cycle (non-blocking, no SDO, no thread): :meth:`send_sync`, :meth:`send_commands`,
:meth:`collect_feedback`, :meth:`poll_events`.

Why the cyclic path is written here on python-can and not with canopen's PDO classes: canopen
delivers received PDOs through callbacks in python-can's Notifier thread, so every cycle would pay
a thread hand-off (about 30 us here, plus the GIL switch interval under load) and share the decoded
values across threads; its ``PdoMap`` encodes variable by variable through the object dictionary.
Here the TPDOs are read with ``bus.recv(timeout)`` in the cycle's own thread and decoded with one
precompiled ``struct.Struct`` per PDO into preallocated arrays; the RPDO frames are preallocated
``can.Message`` objects packed in place. canopen is used where it serves: object dictionaries from
the EDS, the SDO client protocol (:mod:`drivers.sdo`), its abort-code and EMCY tables.

Lockstep: ``pump`` (a callable, e.g. a soft plant's ``process_pending``) is called whenever the
master waits outside the cycle, so a plant in the same thread can answer. In the cycle the caller
runs the plant between the sends and :meth:`collect_feedback`.

Units: SI at the interface (m, N, s); counts and per mille of rated force only inside.
"""

from __future__ import annotations

import struct
import time
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError

from drivers import cia402
from drivers.bus import CanPort
from drivers.busload import fd_length
from drivers.cia402 import State, decode_statusword, transition
from drivers.errors import (ConfigurationMismatchError, DriveError, DriveFaultError,
                            DriveTimeoutError)
from drivers.sdo import PumpedSdoClient, SdoAccess
from drivers.settings import ABORT_CONNECTION, PDO_OBJECTS, DriveSettings, NetworkSettings

#: the EDS of the simulated drive (a real drive's EDS replaces it via NetworkSettings.eds)
DEFAULT_EDS = str(Path(__file__).resolve().parent.parent / "config" / "arrow-drive.eds")

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
NMT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
MODE_HOMING, MODE_CST = 6, 10

# frame kinds of the dispatcher
_K_TPDO, _K_HEARTBEAT, _K_EMCY, _K_SDO = 0, 1, 2, 3

#: CiA 402 / CiA 301 EMCY codes with a meaning of their own (the rest: canopen's class table)
EMCY_MEANINGS = {
    0x0000: "error reset / no error",
    0x2310: "continuous over-current (sustained force saturation)",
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


class CopyableMessage(can.Message):
    """A ``can.Message`` whose deep copy is cheap.

    python-can's ``virtual`` bus deep-copies every frame it delivers; ``Message.__deepcopy__`` runs
    the full constructor and deep-copies the data through ``copy``'s reduce protocol (about 5 us
    per frame here, 19 frames per cycle).  This one copies the slots directly: the same frame, with
    its own data buffer, so a sender that packs its preallocated frames in place never changes a
    frame already sent.  Used for the frames of the cyclic path (SYNC, RPDOs, heartbeat; the
    simulated drives' TPDOs).
    """

    __slots__ = ()

    def __deepcopy__(self, memo=None) -> "CopyableMessage":
        new = _new_message(CopyableMessage)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        ch = self.channel
        new.channel = ch if ch is None or type(ch) in (str, int) else deepcopy(ch, memo)
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


_new_message = object.__new__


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


class Feedback:
    """Preallocated feedback, overwritten in place by every :meth:`Master.collect_feedback`."""

    def __init__(self, n: int):
        self.statusword = np.zeros(n, dtype=np.uint16)     #: 0x6041
        self.position_m = np.zeros(n)                      #: 0x6064, m
        self.velocity_m_s = np.full(n, np.nan)             #: 0x606C, m/s (NaN unless mapped)
        self.torque_permille = np.zeros(n, dtype=np.int16)  #: 0x6077 (0 unless mapped)
        self.digital_inputs = np.zeros(n, dtype=np.uint32)  #: 0x60FD (0 unless mapped)
        self.home_switch = np.zeros(n, dtype=bool)         #: 0x60FD bit 2
        self.fresh = np.zeros(n, dtype=bool)               #: the TPDO with 0x6064 arrived this cycle
        self.missed = np.zeros(n, dtype=np.int64)          #: cycles in a row without it


class _Port:
    """A bus as the master uses it: its CanPort, its drives and the dispatch table."""

    def __init__(self, port: CanPort):
        self.port = port
        self.name = port.name
        self.fd = port.settings.fd
        self.handlers: dict[int, tuple[int, int]] = {}     # can_id -> (kind, drive index)
        self.tpdos: dict[int, tuple] = {}                  # can_id -> (drive, Struct, targets, is_feedback)
        self.n_feedback = 0
        self.missing = 0                                   # feedback TPDOs (0x6064) not in yet
        self.n_every_sync = 0                              # TPDOs sent on every SYNC
        self.pending = 0                                   # of those, not in yet this cycle
        self.seen: list[int] = []                          # per every-SYNC TPDO: cycle last seen
        self.sync = CopyableMessage(arbitration_id=0x080, data=b"", is_extended_id=False)
        self.heartbeat: can.Message | None = None


class Master:
    """Master of ``net.drives``; see the module docstring.

    :param net: buses, drives, cycle rate, master node-ID and heartbeat.
    :param buses: already-open python-can buses by bus name (tests); the rest are opened from
        the settings (:func:`drivers.bus.open_bus`).
    :param pump: called while the master waits outside the cycle (lockstep plant in the same thread).
    :param clock: seconds for heartbeats (producer and consumer); default ``time.monotonic``. In
        lockstep pass the simulated time.
    """

    SDO_TIMEOUT_S = 0.3           # seconds, per SDO reply
    BOOT_TIMEOUT_S = 2.0          # seconds, for every boot-up after NMT reset node
    STATE_TIMEOUT_S = 1.0         # seconds, to reach a 402 state or finish homing
    FEEDBACK_WAIT_S = 0.01        # seconds, per mini cycle outside the daemon's cycle

    def __init__(self, net: NetworkSettings, *, buses: dict[str, can.BusABC] | None = None,
                 pump: Callable[[], object] | None = None, clock: Callable[[], float] | None = None,
                 record: dict[str, str] | None = None):
        self.net = net
        self.drives: tuple[DriveSettings, ...] = net.drives
        self.n = n = len(net.drives)
        self.pump = pump
        self.clock = clock or time.monotonic
        self.period_s = 1.0 / net.cycle_rate_hz
        buses = buses or {}
        record = record or {}
        self._ports: list[_Port] = []
        self._closed = False
        try:
            for b in net.buses:
                if not net.drives_on(b.name):
                    continue
                self._ports.append(_Port(CanPort(b, buses.get(b.name), record.get(b.name))))
        except BaseException:
            self.close()
            raise
        port_of = {p.name: p for p in self._ports}
        self._drive_port = [port_of[d.bus] for d in self.drives]
        eds = net.eds or DEFAULT_EDS
        self.od = [canopen.import_od(eds, d.node_id) for d in self.drives]
        self.sdo = [SdoAccess(PumpedSdoClient(d.node_id, self.od[i], self._drive_port[i].port.send,
                                              self._waiter(self._drive_port[i]), self.SDO_TIMEOUT_S),
                              self.od[i]) for i, d in enumerate(self.drives)]
        self.feedback = fb = Feedback(n)
        self._pos_counts = np.zeros(n, dtype=np.int64)
        self._vel_counts = np.zeros(n, dtype=np.int64)
        self._m_per_count = np.array([d.direction / d.counts_per_m for d in self.drives])
        self._permille_per_n = np.array([d.direction * d.permille_per_n for d in self.drives])
        self._max_permille = np.array([float(d.max_torque_permille) for d in self.drives])
        self._torque_f = np.zeros(n)
        self._torque = np.zeros(n, dtype=np.int64)
        self._nan = np.zeros(n, dtype=bool)
        self._last_cw = np.zeros(n, dtype=np.int64)
        self._has_velocity = any(0x606C in p.objects for d in self.drives for p in d.tpdos)
        self._has_inputs = any(0x60FD in p.objects for d in self.drives for p in d.tpdos)
        self._din_bit = np.zeros(n, dtype=np.uint32)
        targets_of = {0x6041: fb.statusword, 0x6064: self._pos_counts, 0x606C: self._vel_counts,
                      0x6077: fb.torque_permille, 0x60FD: fb.digital_inputs}
        self._rpdo: list[tuple] = []        # (port, msg, struct, kinds)
        for i, d in enumerate(self.drives):
            p = self._drive_port[i]
            nid = d.node_id
            p.handlers[0x700 + nid] = (_K_HEARTBEAT, i)
            p.handlers[0x080 + nid] = (_K_EMCY, i)
            p.handlers[0x580 + nid] = (_K_SDO, i)
            for t in d.tpdos:
                st = struct.Struct("<" + "".join(PDO_OBJECTS[o][0] for o in t.objects))
                feedback = 0x6064 in t.objects
                slot = -1
                if t.every == 1:             # due on every SYNC: the cycle waits for it too
                    slot = p.n_every_sync
                    p.n_every_sync += 1
                    p.seen.append(-1)
                p.tpdos[d.tpdo_cob_id(t.number)] = (i, st, tuple(targets_of[o] for o in t.objects),
                                                    feedback, slot)
                p.handlers[d.tpdo_cob_id(t.number)] = (_K_TPDO, i)
                p.n_feedback += feedback
            for r in d.rpdos:
                st = struct.Struct("<" + "".join(PDO_OBJECTS[o][0] for o in r.objects))
                size = fd_length(st.size) if p.fd else st.size
                msg = CopyableMessage(arbitration_id=d.rpdo_cob_id(r.number), data=bytearray(size),
                                  is_extended_id=False, is_fd=p.fd, bitrate_switch=p.fd)
                kinds = tuple(0 if o == 0x6040 else 1 for o in r.objects)
                self._rpdo.append((p.port, msg, st, kinds, i))
        for p in self._ports:
            p.heartbeat = CopyableMessage(arbitration_id=0x700 + net.master_node_id,
                                          data=bytearray([0x05]), is_extended_id=False)
        self._hb_period = net.master_heartbeat_ms * 1e-3
        self._hb_next = 0.0
        self._hb_timeout = [d.heartbeat_timeout_ms * 1e-3 for d in self.drives]
        self._hb_deadline = [float("inf")] * n
        self._hb_lost = [False] * n
        self.nmt_state = ["UNKNOWN"] * n
        self._booted = [False] * n
        self._started = False
        self._events: list[DriveEvent] = []
        self.cycles = 0
        self.stale_frames = 0   #: TPDOs that arrived after their cycle's collect_feedback
        self.bad_frames = 0     #: TPDOs too short for their mapping

    # ------------------------------------------------------------------ receiving
    def _waiter(self, port: _Port) -> Callable[[float], None]:
        def wait(timeout: float) -> None:
            self._wait(port, timeout)
        return wait

    def _wait(self, port: _Port, timeout: float) -> None:
        """Let a lockstep plant run, then handle what arrived (blocking at most ``timeout``)."""
        if self.pump is not None:
            self.pump()
        got = self._drain()
        if not got:
            msg = port.port.recv(min(timeout, 0.005))
            if msg is not None:
                self._handle(port, msg)

    def _drain(self) -> int:
        count = 0
        for p in self._ports:
            while True:
                msg = p.port.recv(0.0)
                if msg is None:
                    break
                self._handle(p, msg)
                count += 1
        return count

    def _handle(self, p: _Port, msg: can.Message) -> None:
        entry = p.handlers.get(msg.arbitration_id)
        if entry is None:
            return
        kind, i = entry
        if kind == _K_TPDO:
            self._decode_tpdo(p, msg, stale=True)
        elif kind == _K_HEARTBEAT:
            self._on_heartbeat(i, msg.data)
        elif kind == _K_EMCY:
            self._on_emcy(i, msg.data)
        else:
            self.sdo[i].client.on_response(msg.arbitration_id, msg.data, msg.timestamp)

    def _decode_tpdo(self, p: _Port, msg: can.Message, stale: bool) -> None:
        i, st, targets, feedback, slot = p.tpdos[msg.arbitration_id]
        data = msg.data
        if len(data) < st.size:
            self.bad_frames += 1
            return
        values = st.unpack_from(data)
        for k in range(len(targets)):
            targets[k][i] = values[k]
        if stale:
            if feedback:
                self.stale_frames += 1
            return
        if slot >= 0 and p.seen[slot] != self.cycles:
            p.seen[slot] = self.cycles
            p.pending -= 1
        if feedback and not self.feedback.fresh[i]:
            self.feedback.fresh[i] = True
            p.missing -= 1

    def _on_heartbeat(self, i: int, data: bytearray) -> None:
        state = data[0] & 0x7F if data else 0
        now = self.clock()
        self._hb_deadline[i] = now + self._hb_timeout[i]
        name = NMT_STATES.get(state, f"0x{state:02X}")
        d = self.drives[i]
        if state == 0:
            self._booted[i] = True
            if self._started:
                self._events.append(DriveEvent("boot_up", i, d.node_id,
                                               f"drive {d.name} (node {d.node_id}) rebooted (boot-up)"))
        elif self._started and state != 0x05 and self.nmt_state[i] == "OPERATIONAL":
            self._events.append(DriveEvent("nmt_state", i, d.node_id,
                                           f"drive {d.name} (node {d.node_id}) left OPERATIONAL: {name}",
                                           data=bytes(data)))
        if self._hb_lost[i]:
            self._hb_lost[i] = False
        self.nmt_state[i] = name

    def _on_emcy(self, i: int, data: bytearray) -> None:
        d = self.drives[i]
        raw = bytes(data).ljust(8, b"\0")
        code, register = struct.unpack_from("<HB", raw)
        kind = "emcy_reset" if code & 0xFF00 == 0 else "emcy"
        self._events.append(DriveEvent(kind, i, d.node_id,
                                       f"drive {d.name} (node {d.node_id}): EMCY 0x{code:04X} "
                                       f"({emcy_meaning(code, register)})",
                                       code=code, register=register, data=raw[3:8]))

    # ------------------------------------------------------------------ the cycle
    def send_sync(self) -> None:
        """Start a cycle: the master's heartbeat when due, then SYNC on every bus.

        Frames still queued from the last cycle are handled first (heartbeats, EMCYs; a late TPDO
        is counted in :attr:`stale_frames`, never taken as this cycle's feedback).
        """
        now = self.clock()
        if now >= self._hb_next:
            self._hb_next = max(self._hb_next + self._hb_period, now)
            for p in self._ports:
                p.port.send(p.heartbeat)  # type: ignore[arg-type]
        self._drain()
        self.feedback.fresh[:] = False
        for p in self._ports:
            p.missing = p.n_feedback
            p.pending = p.n_every_sync
            p.port.send(p.sync)
        self.cycles += 1

    def send_commands(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """RPDOs: controlwords (uint16) and forces in N, converted to per mille of rated force,
        clipped to 0x6072 and packed as i16. The drives apply them at the next SYNC."""
        tq = self._torque_f
        np.multiply(force_n, self._permille_per_n, out=tq)
        nan = np.isnan(tq, out=self._nan)
        if nan.any():                      # NaN -> 0; +-Inf are clipped to 0x6072 below
            tq[nan] = 0.0
        np.clip(tq, -self._max_permille, self._max_permille, out=tq)
        np.rint(tq, out=tq)
        self._torque[:] = tq
        self._last_cw[:] = controlword
        cw, t = self._last_cw.tolist(), self._torque.tolist()
        for port, msg, st, kinds, i in self._rpdo:
            if kinds == (0, 1):
                st.pack_into(msg.data, 0, cw[i], t[i])
            elif kinds == (1, 0):
                st.pack_into(msg.data, 0, t[i], cw[i])
            elif kinds == (0,):
                st.pack_into(msg.data, 0, cw[i])
            else:
                st.pack_into(msg.data, 0, t[i])
            port.send(msg)

    def collect_feedback(self, deadline_s: float) -> Feedback:
        """Read the buses until every TPDO due on this SYNC is in (not only the position TPDO: a
        digital-input TPDO left queued would reach the cycle one SYNC late) or ``deadline_s``
        (``time.monotonic()`` seconds) passes; returns :attr:`feedback` (updated in place)."""
        fb = self.feedback
        for p in self._ports:
            port = p.port
            handlers, tpdos = p.handlers, p.tpdos
            while p.pending > 0 or p.missing > 0:
                remaining = deadline_s - time.monotonic()
                msg = port.recv(remaining if remaining > 0.0 else 0.0)
                if msg is None:
                    break
                cid = msg.arbitration_id
                if cid in tpdos:
                    self._decode_tpdo(p, msg, stale=False)
                elif cid in handlers:
                    self._handle(p, msg)
        np.multiply(self._pos_counts, self._m_per_count, out=fb.position_m)
        if self._has_velocity:
            np.multiply(self._vel_counts, self._m_per_count, out=fb.velocity_m_s)
        if self._has_inputs:
            np.bitwise_and(fb.digital_inputs, 0x4, out=self._din_bit)
            np.not_equal(self._din_bit, 0, out=fb.home_switch)
        fb.missed += 1
        fb.missed[fb.fresh] = 0
        return fb

    _NO_EVENTS: tuple = ()

    def poll_events(self) -> Sequence[DriveEvent]:
        """Heartbeat timeouts and EMCYs since the last call (an empty tuple in the common case)."""
        if self._started:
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
        if not self._events:
            return self._NO_EVENTS
        events, self._events = self._events, []
        return events

    def states(self) -> list[State]:
        return [decode_statusword(int(s)) for s in self.feedback.statusword]

    # ------------------------------------------------------------------ NMT and boot
    def nmt(self, command: int, drive: int | None = None) -> None:
        """Send an NMT command to one drive (0-based index) or to every drive."""
        targets = range(self.n) if drive is None else [drive]
        for i in targets:
            self._drive_port[i].port.send(can.Message(arbitration_id=0x000, is_extended_id=False,
                                                      data=bytes([command, self.drives[i].node_id])))

    def boot(self, reset: bool = True) -> None:
        """NMT reset node and wait for every boot-up (``reset=False``: NMT pre-operational and
        check that every drive answers an SDO read of 0x1000).

        :raises DriveTimeoutError: naming the drives that did not boot.
        """
        self._started = False
        if not reset:
            self.nmt(NMT_PRE_OPERATIONAL)
        else:
            self._drain()                        # boot-ups from before the reset do not count
            self._booted = [False] * self.n
            self.nmt(NMT_RESET_NODE)
            deadline = time.monotonic() + self.BOOT_TIMEOUT_S
            while not all(self._booted):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    silent = [f"{d.name} (node {d.node_id})" for d, b in zip(self.drives, self._booted) if not b]
                    raise DriveTimeoutError(None, f"no boot-up within {self.BOOT_TIMEOUT_S:g} s after "
                                            f"NMT reset node from {', '.join(silent)}", state="BOOT-UP")
                self._wait(self._drive_port[self._booted.index(False)], remaining)
        for i, d in enumerate(self.drives):
            device_type = int(self.sdo[i].read(0x1000))
            if device_type & 0xFFFF != 402:
                raise DriveError(d.node_id, f"device type 0x{device_type:08X} is not a CiA 402 drive")
            self.nmt_state[i] = "PRE-OPERATIONAL"

    def configuration(self, i: int) -> list[tuple[int, int, int, str]]:
        """(index, subindex, value, what) of every object written to drive ``i``, in order."""
        d, net, od = self.drives[i], self.net, self.od[i]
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

    def configure(self, i: int) -> None:
        """Write drive ``i``'s configuration by SDO and read every value back.

        :raises SdoAbortError: naming the drive, the object and the abort code's meaning.
        :raises ConfigurationMismatchError: when a value read back differs.
        """
        sdo = self.sdo[i]
        for index, sub, value, what in self.configuration(i):
            sdo.write(index, sub, value)
            back = sdo.read(index, sub)
            if back != value:
                raise ConfigurationMismatchError(
                    self.drives[i].node_id, f"0x{index:04X}:{sub:02X} ({what}): wrote {value}, read back {back}")

    def start(self, reset: bool = True) -> None:
        """Boot, configure every drive in PRE-OPERATIONAL, NMT start, arm the heartbeat watch."""
        self.boot(reset)
        for i in range(self.n):
            self.configure(i)
        self.nmt(NMT_START)
        if self.pump is not None:
            self.pump()
        now = self.clock()
        for i in range(self.n):
            self._hb_deadline[i] = now + self._hb_timeout[i]
            self._hb_lost[i] = False
            self.nmt_state[i] = "OPERATIONAL"
        self._hb_next = now
        self._started = True

    # ------------------------------------------------------------------ SDO outside the cycle
    def read_object(self, i: int, index: int, subindex: int = 0):
        return self.sdo[i].read(index, subindex)

    def write_object(self, i: int, index: int, subindex: int, value) -> None:
        self.sdo[i].write(index, subindex, value)

    def read_digital_inputs(self, i: int) -> int:
        """0x60FD of drive ``i`` by SDO (outside the cycle)."""
        return int(self.sdo[i].read(0x60FD))

    def read_home_switch(self, i: int) -> bool:
        """0x60FD bit 2 by SDO; in the cycle map 0x60FD into a TPDO and use ``feedback.home_switch``."""
        return bool(self.read_digital_inputs(i) & 0x4)

    def set_home_offset(self, i: int, offset_m: float) -> None:
        """0x607C by SDO (the offset a homing method 35/37 applies)."""
        d = self.drives[i]
        self.write_object(i, 0x607C, 0, d.counts(offset_m))

    # ------------------------------------------------------------------ blocking helpers
    def _mini_cycle(self, controlword: np.ndarray) -> Feedback:
        self.send_sync()
        if self.pump is not None:
            self.pump()
        fb = self.collect_feedback(time.monotonic() + self.FEEDBACK_WAIT_S)
        self.send_commands(controlword, np.zeros(self.n))
        if self.pump is None:
            time.sleep(self.period_s)
        return fb

    def run_to(self, target: State, drives: Sequence[int] | None = None,
               timeout_s: float | None = None) -> list[State]:
        """Drive the chosen drives (default all) to ``target`` through the state machine, with
        SYNC, RPDOs and TPDOs (zero force); the others hold their state.

        :raises DriveTimeoutError: naming the first drive that did not get there and its state.
        """
        chosen = set(range(self.n) if drives is None else drives)
        timeout = self.STATE_TIMEOUT_S if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        cw = self._last_cw.astype(np.uint16)     # first cycle: repeat what was last sent
        fb = self._mini_cycle(cw)
        while True:
            states = self.states()
            if all(states[i] is target for i in chosen) and all(fb.fresh[i] for i in chosen):
                return states
            if time.monotonic() > deadline:
                i = next(i for i in sorted(chosen) if states[i] is not target or not fb.fresh[i])
                d = self.drives[i]
                why = "" if fb.fresh[i] else " (no TPDO this cycle)"
                raise DriveTimeoutError(d.node_id, f"drive {d.name} stuck in {states[i]} on the way to "
                                        f"{target} after {timeout:g} s{why}", state=states[i])
            for i in range(self.n):
                s = states[i]
                aim = target if i in chosen else (s if s in cia402.TARGETS else State.SWITCH_ON_DISABLED)
                c = transition(s, aim)
                if c & cia402.CW_FAULT_RESET and self._last_cw[i] & cia402.CW_FAULT_RESET:
                    c = cia402.CW_DISABLE_VOLTAGE       # bit 7 low once: the reset acts on the edge
                cw[i] = c
            fb = self._mini_cycle(cw)

    def enable(self, drives: Sequence[int] | None = None) -> None:
        """Fault reset if needed, shutdown, switch on, enable operation."""
        self.run_to(State.OPERATION_ENABLED, drives)

    def disable(self, drives: Sequence[int] | None = None) -> None:
        self.run_to(State.SWITCH_ON_DISABLED, drives)

    def quick_stop(self, drives: Sequence[int] | None = None) -> None:
        self.run_to(State.QUICK_STOP_ACTIVE, drives)

    def home_on_current_position(self, positions_m: Sequence[float], drives: Sequence[int] | None = None,
                                 method: int = 37) -> None:
        """Homing method 35/37 on drives in OPERATION ENABLED: after it, each drive's 0x6064 reads
        ``positions_m[i]`` at the carriage's current position. Writes 0x607C, 0x6098, 0x6060 = 6 by
        SDO, raises controlword bit 4 until statusword bit 12 (homing attained), back to mode 10.

        :raises DriveError: on statusword bit 13 (homing error); DriveTimeoutError on no answer.
        """
        if method not in (35, 37):
            raise ValueError(f"homing on the current position is method 35 or 37, got {method}")
        chosen = list(range(self.n) if drives is None else drives)
        for i in chosen:
            self.set_home_offset(i, positions_m[i])
            self.write_object(i, 0x6098, 0, method)
            self.write_object(i, 0x6060, 0, MODE_HOMING)
        hold = np.full(self.n, cia402.CW_ENABLE_OPERATION, dtype=np.uint16)
        self._mini_cycle(hold)                   # bit 4 low first: homing starts on its rising edge
        start = hold.copy()
        start[chosen] |= cia402.CW_HOMING_START
        deadline = time.monotonic() + self.STATE_TIMEOUT_S
        try:
            while True:
                fb = self._mini_cycle(start)
                sw = fb.statusword
                for i in chosen:
                    if fb.fresh[i] and sw[i] & cia402.SW_HOMING_ERROR:
                        raise DriveError(self.drives[i].node_id, f"homing method {method} failed "
                                         f"(statusword 0x{int(sw[i]):04X})")
                if all(fb.fresh[i] and sw[i] & cia402.SW_HOMING_ATTAINED for i in chosen):
                    break
                if time.monotonic() > deadline:
                    i = next(i for i in chosen if not sw[i] & cia402.SW_HOMING_ATTAINED)
                    st = decode_statusword(int(sw[i]))
                    raise DriveTimeoutError(self.drives[i].node_id, f"homing not attained in "
                                            f"{self.STATE_TIMEOUT_S:g} s (state {st}, statusword "
                                            f"0x{int(sw[i]):04X})", state=st)
        finally:
            self._mini_cycle(hold)
            for i in chosen:
                self.write_object(i, 0x6060, 0, MODE_CST)

    def raise_for_events(self, events: Sequence[DriveEvent]) -> None:
        """Raise :class:`DriveFaultError` for the first fault-like event (tests, tools)."""
        for e in events:
            if e.kind != "emcy_reset":
                raise DriveFaultError(e.node_id, e.message)

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Close every bus (and its recording); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for p in self._ports:
            p.port.close()

    def __enter__(self) -> "Master":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
