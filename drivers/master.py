"""The CANopen master of a set of CiA 402 drives on one or more buses: a facade over its parts.

- :mod:`drivers.cyclic`: the cyclic codec (SYNC, RPDOs, TPDOs) on a frame port per bus;
- :mod:`drivers.events`: heartbeats (consumer and producer), EMCY, NMT state, boot-ups;
- :mod:`drivers.configuration`: boot and the SDO configuration (:func:`configuration`);
- :mod:`drivers.statewalk`: the CiA 402 state walks and homing on the current position.

Outside the cycle (blocking, SDO): :meth:`Master.start` boots (NMT reset node, wait for the boot-up;
drives powered on late are awaited as ``NetworkSettings.boot_wait_s`` says, reported to
:attr:`Master.on_awaiting`), configures every drive in PRE-OPERATIONAL (each object written and read back) and starts it.

In the cycle (non-blocking, no SDO, no thread): :meth:`send_sync`, :meth:`send_commands`,
:meth:`collect_feedback`, :meth:`poll_events`.

The cyclic path per bus: when python-can's bus has a raw socket (``socketcan``: its ``socket``;
``udp_can``: :meth:`drivers.udpcan.UdpCanBus.raw_frame_sockets`) and the bus is not recorded, the
codec sends and receives SocketCAN structs on that socket with kernel filters set to the COB-IDs
of this master's drives (:class:`drivers.frameports.RawFramePort`), batched: every RPDO of a bus in
one ``sendmmsg``, every queued frame in one ``recvmmsg``, packed and decoded by the numba kernels
of :mod:`drivers.batchio`; otherwise (``virtual``, recorded
buses, other interfaces) it goes through python-can ``send``/``recv``
(:class:`drivers.frameports.PythonCanFramePort`).  Everything else (NMT, SDO requests, recording) is
python-can on the same bus object.  Why not canopen's PDO classes: canopen delivers PDOs through
callbacks in python-can's Notifier thread (a thread hand-off per frame) and
encodes variable by variable; canopen serves the object dictionaries from the EDS, the SDO client
protocol (:mod:`drivers.sdo`), its abort-code and EMCY tables.

Lockstep: ``pump`` (a callable, e.g. a soft plant's ``process_pending``) is called whenever the
master waits outside the cycle, so a plant in the same thread can answer. In the cycle the caller
runs the plant between the sends and :meth:`collect_feedback` (arrowd sends the RPDOs and then the
SYNC at the end of its cycle, and collects the answer at the start of the next).

Units: SI at the interface (m, N, s); counts and per mille of rated force only inside.
"""

from __future__ import annotations

import time
from importlib.resources import files
from typing import Callable, Sequence

import can
import canopen
import numpy as np

from drivers.bus import CanPort
from drivers.canerror import decode_error_frame
from drivers.cia402 import State, decode_statusword
from drivers.commissioning import dump_drive
from drivers.configuration import (  # noqa: F401 (re-exported)
    MODE_CST,
    MODE_HOMING,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    Configurator,
)
from drivers.cyclic import K_BUS_ERROR, K_EMCY, K_HEARTBEAT, CyclicCodec, Feedback  # noqa: F401
from drivers.errors import DriveFaultError
from drivers.events import (  # noqa: F401
    EMCY_MEANINGS,
    ERROR_REGISTER_BITS,
    NMT_STATES,
    BusEvent,
    DriveEvent,
    DriveEvents,
    emcy_meaning,
)
from drivers.faultinfo import FaultInquiries
from drivers.frameports import CopyableMessage, frame_port  # noqa: F401
from drivers.sdo import PumpedSdoClient, SdoAccess
from drivers.settings import DriveSettings, NetworkSettings
from drivers.statewalk import StateWalker

#: the EDS of the simulated drive, shipped inside this package (a real drive's EDS replaces it via
#: NetworkSettings.eds); in the repository drivers/arrow-drive.eds links to config/arrow-drive.eds
DEFAULT_EDS = str(files("drivers") / "arrow-drive.eds")


class Master:
    """Master of ``net.drives``; see the module docstring.

    :param net: buses, drives, cycle rate, master node-ID and heartbeat.
    :param buses: already-open python-can buses by bus name (tests); the rest are opened from
        the settings (:func:`drivers.bus.open_bus`).
    :param pump: called while the master waits outside the cycle (lockstep plant in the same thread).
    :param clock: seconds for heartbeats (producer and consumer); default ``time.monotonic``. In
        lockstep pass the simulated time.
    :param record: a recording path per bus name (such a bus takes the python-can path).
    :raises BusError: a bus could not be opened or refused its receive filters.
    """

    SDO_TIMEOUT_S = 0.3           # seconds, per SDO reply
    BOOT_TIMEOUT_S = 2.0          # seconds, for every boot-up after NMT reset node
    STATE_TIMEOUT_S = 1.0         # seconds, to reach a 402 state or finish homing
    FEEDBACK_WAIT_S = 0.01        # seconds, per mini cycle outside the daemon's cycle
    WAIT_SLICE_S = 0.005          # seconds, longest single wait for a frame outside the cycle
    AWAIT_SLICE_S = 0.1           # seconds, the same while drives that have not booted are awaited
    BOOT_WAIT_S: float | None = 0.0   # seconds from the reset for those (None: indefinitely)
    RAW_SOCKETS = True            # the raw-socket cyclic path where a bus has one

    def __init__(self, net: NetworkSettings, *, buses: dict[str, can.BusABC] | None = None,
                 pump: Callable[[], object] | None = None, clock: Callable[[], float] | None = None,
                 record: dict[str, str] | None = None):
        self.net = net
        self.drives: tuple[DriveSettings, ...] = net.drives
        self.n = n = len(net.drives)
        self.pump = pump
        self.clock = clock or time.monotonic
        self.period_s = 1.0 / net.cycle_rate_hz
        for name, value in (("SDO_TIMEOUT_S", net.sdo_timeout_s), ("BOOT_TIMEOUT_S", net.boot_timeout_s),
                            ("STATE_TIMEOUT_S", net.state_timeout_s)):
            if value is not None:              # else the class default
                setattr(self, name, value)
        self.BOOT_WAIT_S = net.boot_wait_s
        #: called with the drives awaited at start-up (``Configurator.boot``), [] once all booted
        self.on_awaiting: Callable[[list[dict]], None] | None = None
        self._bus_events: list[BusEvent] = []
        buses = buses or {}
        record = record or {}
        self._ports: list[CanPort] = []
        self._closed = False
        try:
            for b in net.buses:
                if net.drives_on(b.name):
                    self._ports.append(CanPort(b, buses.get(b.name), record.get(b.name)))
            index = {p.name: k for k, p in enumerate(self._ports)}
            self._drive_port = [index[d.bus] for d in self.drives]
            self.events = DriveEvents(self.drives, self.clock, net.master_heartbeat_ms)
            self.codec = CyclicCodec(self.drives, [frame_port(p, self.RAW_SOCKETS) for p in self._ports],
                                     self._drive_port, [p.settings.fd for p in self._ports],
                                     self._on_frame, net.master_node_id)
        except BaseException:
            self.close()
            raise
        eds = net.eds or DEFAULT_EDS
        self.od = [canopen.import_od(eds, d.node_id) for d in self.drives]
        self.sdo = [SdoAccess(PumpedSdoClient(d.node_id, self.od[i], self._ports[self._drive_port[i]].send,
                                              self._waiter(i), self.SDO_TIMEOUT_S), self.od[i])
                    for i, d in enumerate(self.drives)]
        self.eds = eds
        self.configurator = Configurator(net, self.od, self.sdo, self.events, self, eds)
        self.feedback: Feedback = self.codec.feedback
        self._last_cw = self.codec.last_cw
        self.walker = StateWalker(self.drives, self._mini_cycle, self._last_cw, self.write_object)
        self.fault_inquiries = FaultInquiries(
            self.drives, [s.client.responses for s in self.sdo],
            [self._ports[self._drive_port[i]].send for i in range(n)], self.clock)

    # ------------------------------------------------------------------ parts' state
    @property
    def cycles(self) -> int:
        return self.codec.cycles

    @property
    def stale_frames(self) -> int:
        """TPDOs that arrived after their cycle's collect_feedback."""
        return self.codec.stale_frames

    @property
    def bad_frames(self) -> int:
        """TPDOs too short for their mapping."""
        return self.codec.bad_frames

    @property
    def raw_path(self) -> dict[str, bool]:
        """Per bus name: True when the cycle uses the bus's raw socket."""
        return {p.name: raw for p, raw in zip(self._ports, self.codec.raw)}

    @property
    def nmt_state(self) -> list[str]:
        return self.events.nmt_state

    # ------------------------------------------------------------------ receiving
    def _on_frame(self, kind: int, i: int, can_id: int, data: bytes, timestamp: float) -> None:
        if kind == K_HEARTBEAT:
            self.events.on_heartbeat(i, data)
        elif kind == K_EMCY:
            self.events.on_emcy(i, data)
        elif kind == K_BUS_ERROR:             # i: the bus's index
            err = decode_error_frame(can_id, data)
            if err.severity != "ignore":
                name = self._ports[i].name
                self._bus_events.append(BusEvent(
                    err.severity, name, f"bus {name!r} ({self._ports[i].settings.channel}): {err.what}", err))
        else:
            self.sdo[i].client.on_response(can_id, data, timestamp)

    def _waiter(self, i: int) -> Callable[[float], None]:
        def wait(timeout: float) -> None:
            self._wait_drive(i, timeout)
        return wait

    def _wait_drive(self, i: int, timeout: float, slice_s: float | None = None) -> None:
        """Let a lockstep plant run, then handle what arrived (blocking at most ``timeout``, and
        at most ``slice_s`` (default :attr:`WAIT_SLICE_S`), on drive ``i``'s bus)."""
        if self.pump is not None:
            self.pump()
        if self.events.started and self.events.heartbeat_due(self.clock()):
            self.codec.send_heartbeat()        # an SDO while running (re-commissioning) keeps it
        if not self.codec.drain():
            k = self._drive_port[i]
            frame = self.codec.recv(k, min(timeout, self.WAIT_SLICE_S if slice_s is None else slice_s))
            if frame is not None:
                self.codec.handle(k, frame)

    def _drain(self) -> int:
        return self.codec.drain()

    # ------------------------------------------------------------------ the cycle
    def send_sync(self) -> None:
        """Start a cycle: the master's heartbeat when due, then SYNC on every bus.

        Frames still queued from the last cycle are handled first (heartbeats, EMCYs; a late TPDO
        is counted in :attr:`stale_frames`, never taken as this cycle's feedback).

        :raises BusError: a bus refused a frame.
        """
        if self.events.heartbeat_due(self.clock()):
            self.codec.send_heartbeat()
        self.codec.drain()
        self.codec.send_sync()

    def send_commands(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """RPDOs: controlwords (uint16) and forces in N, converted to per mille of rated force,
        clipped to 0x6072 and packed as i16. The drives apply them at the next SYNC."""
        self.codec.send_commands(controlword, force_n)

    def end_cycle(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """:meth:`send_commands` then :meth:`send_sync`: the end of a cycle (the frames queued
        between handled as there).  When the master's heartbeat is not due, one compiled call on
        the batched raw path (``drivers.batchio.end_cycle_kernel``).

        :raises BusError: a bus refused a frame.
        """
        if self.events.heartbeat_due(self.clock()):
            self.codec.send_commands(controlword, force_n)
            self.codec.send_heartbeat()
            self.codec.drain()
            self.codec.send_sync()
            return
        self.codec.end_cycle(controlword, force_n)

    def collect_feedback(self, deadline_s: float) -> Feedback:
        """Read the buses until every TPDO due on this SYNC is in (not only the position TPDO: a
        digital-input TPDO left queued would reach the cycle one SYNC late) or ``deadline_s``
        (``time.monotonic()`` seconds) passes; returns :attr:`feedback` (updated in place)."""
        return self.codec.collect(deadline_s)

    def poll_events(self) -> Sequence[DriveEvent]:
        """Heartbeat timeouts, EMCYs and finished fault inquiries (:meth:`inquire_fault`) since
        the last call (an empty tuple in the common case).

        A heartbeat is lost only when none is waiting either: before a deadline counts, the frames
        queued behind the cycle's TPDOs are handled (the cycle reads only until its TPDOs are in).
        """
        if self.events.overdue():
            self._drain()
        events = self.events.poll()
        if self.fault_inquiries.pending:
            done = self.fault_inquiries.poll()
            if done:
                events = [*events, *done]
        return events

    def inquire_fault(self, i: int) -> None:
        """Start reading drive ``i``'s error code 0x603F and error register 0x1001 without blocking
        (:mod:`drivers.faultinfo`); :meth:`poll_events` returns the ``drive_fault`` event with
        both once they are in.  Call it when the drive's statusword turns to FAULT."""
        self.fault_inquiries.start(i)

    def poll_bus_events(self) -> Sequence[BusEvent]:
        """The error frames' :class:`BusEvent` since the last call (bus-off, error passive, ...;
        an empty tuple in the common case)."""
        if not self._bus_events:
            return ()
        events, self._bus_events = self._bus_events, []
        return events

    def states(self) -> list[State]:
        return [decode_statusword(int(s)) for s in self.feedback.statusword]

    # ------------------------------------------------------------------ NMT, boot, configuration
    def nmt(self, command: int, drive: int | None = None) -> None:
        """Send an NMT command to one drive (0-based index) or to every drive."""
        targets = range(self.n) if drive is None else [drive]
        for i in targets:
            self._ports[self._drive_port[i]].send(can.Message(
                arbitration_id=0x000, is_extended_id=False, data=bytes([command, self.drives[i].node_id])))

    def boot(self, reset: bool = True) -> None:
        """NMT reset node and wait for every boot-up (``reset=False``: NMT pre-operational and
        check that every drive answers an SDO read of 0x1000); drives silent after
        :attr:`BOOT_TIMEOUT_S` are awaited for :attr:`BOOT_WAIT_S` from the reset and reported
        to :attr:`on_awaiting` (:meth:`Configurator.boot`).

        :raises DriveTimeoutError: naming the drives that did not boot.
        """
        self.configurator.boot(reset, self.BOOT_TIMEOUT_S, self.BOOT_WAIT_S, self.on_awaiting)

    def configuration(self, i: int) -> list[tuple[int, int, int, str]]:
        """(index, subindex, value, what) of every object written to drive ``i``, in order."""
        return self.configurator.configuration(i)

    def configure(self, i: int) -> None:
        """Write drive ``i``'s configuration by SDO and read every value back.

        :raises SdoAbortError: naming the drive, the object and the abort code's meaning.
        :raises ConfigurationMismatchError: when a value read back differs.
        """
        self.configurator.configure(i)

    def start(self, reset: bool = True) -> None:
        """Boot, configure every drive in PRE-OPERATIONAL, NMT start, arm the heartbeat watch.  A
        configuration that stops half-way (an SDO abort, a mismatch) resets the drives
        (:meth:`Configurator.restore`) before the error goes on: the bus as the master found it."""
        self.boot(reset)
        try:
            for i in range(self.n):
                self.configure(i)
        except BaseException:
            self.configurator.restore()
            if self.pump is not None:
                self.pump()
            raise
        self.nmt(NMT_START)
        if self.pump is not None:
            self.pump()
        self.events.arm()

    def rebooted(self) -> list[int]:
        """The drives whose boot-up came while running (:attr:`DriveEvents.rebooted`)."""
        return [i for i, r in enumerate(self.events.rebooted) if r]

    def recommission(self, i: int) -> None:
        """Drive ``i`` rebooted while running: the checks of a start (device type, identity,
        modes), its configuration (:meth:`configure`), NMT start, its heartbeat watched again.
        Blocking (SDO); the master's heartbeat goes on while it waits.

        :raises DriveError: as :meth:`start` (the drive stays marked rebooted).
        """
        self.configurator.check_drive(i)
        self.configure(i)
        self.nmt(NMT_START, i)
        if self.pump is not None:
            self.pump()
        self.events.rearm(i)

    # ------------------------------------------------------------------ SDO outside the cycle
    def dump_drive(self, i: int, path) -> tuple[int, list[str]]:
        """Every readable object of drive ``i`` into a DCF at ``path``
        (:func:`drivers.commissioning.dump_drive`): (objects read, refusals)."""
        return dump_drive(self.sdo[i], self.eds, path)

    def read_object(self, i: int, index: int, subindex: int = 0):
        return self.sdo[i].read(index, subindex)

    def write_object(self, i: int, index: int, subindex: int, value) -> None:
        self.sdo[i].write(index, subindex, value)

    def read_digital_inputs(self, i: int) -> int:
        """0x60FD of drive ``i`` by SDO (outside the cycle)."""
        return int(self.sdo[i].read(0x60FD))

    def read_home_switch(self, i: int) -> bool:
        """The home switch (``drives.*.home_switch``: 0x60FD bit 2, active high, unless configured) by
        SDO; in the cycle map 0x60FD into a TPDO and use ``feedback.home_switch``."""
        d = self.drives[i]
        return bool((self.read_digital_inputs(i) ^ d.home_switch_invert) & d.home_switch_mask)

    def set_home_offset(self, i: int, offset_m: float) -> None:
        """0x607C by SDO (the offset a homing method 35/37 applies)."""
        self.write_object(i, 0x607C, 0, self.drives[i].counts(offset_m))

    # ------------------------------------------------------------------ state walks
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
        return self.walker.run_to(target, drives, self.STATE_TIMEOUT_S if timeout_s is None else timeout_s)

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
        self.walker.home_on_current_position(positions_m, drives, method, self.STATE_TIMEOUT_S)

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
            p.close()

    def __enter__(self) -> "Master":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
