"""The cyclic codec: SYNC and RPDOs out, TPDOs in, as frames on a frame-level port.

:class:`CyclicCodec` packs the SYNC and the RPDOs into preallocated frames and unpacks the TPDOs
with one precompiled ``struct.Struct`` per PDO into preallocated arrays (:class:`Feedback`); every
other frame of the master's drives (heartbeat, EMCY, SDO reply) goes to the ``on_frame`` callback.

Two frame ports, one codec:

- :class:`RawFramePort`: the bus's own socket, frames as SocketCAN structs (``struct can_frame``
  16 bytes, ``struct canfd_frame`` 72 bytes, :mod:`drivers.canframe`): ``sock.send(buf)`` of
  preallocated buffers and ``sock.recv_into(buf)`` into one receive buffer, both MSG_DONTWAIT,
  ``select`` for a timeout.  Kernel filters pass only the COB-IDs of the master's drives (data
  frames with an 11-bit identifier: CAN_EFF_FLAG and CAN_RTR_FLAG are in every mask).  Used on
  python-can's ``socketcan`` (its ``socket``; CAN_RAW_FILTER) and on ``udp_can`` (same structs,
  filters compiled to a socket filter).
- :class:`PythonCanFramePort`: python-can ``send``/``recv`` of preallocated :class:`CopyableMessage`
  frames, for buses without a raw socket (``virtual``: the lockstep soft plant) and for recorded
  buses (the recorder sees python-can messages).  No filters are set there: python-can filters a
  virtual bus in Python, on every frame; the codec's table lookup does the same job.

On a raw port the cycle itself (``send_sync``, ``send_commands``, ``collect``, ``drain``) takes the
batched, compiled path of :mod:`drivers.batchio` (default :attr:`CyclicCodec.BATCHED`; per codec
``batched=``): the RPDOs of a bus packed by a numba kernel into one buffer and sent with one
``sendmmsg``, its TPDOs read with ``recvmmsg`` and decoded by one kernel through a ``can_id`` table,
the syscalls made from inside the kernels.  There the kernel stamps every frame it receives
(SO_TIMESTAMPNS), so the cycle's end (:meth:`CyclicCodec.end_cycle`) is one ``sendmmsg`` per bus of
its RPDOs and its SYNC, with nothing drained before the SYNC: a TPDO received before its bus's SYNC
was sent is stale when the next ``collect`` reads it, as the drain would have counted it
(``receive_timestamps=False``, or a socket that gives none: RPDOs, drain, SYNC, three calls).
The port's per-frame ``send``/``recv`` stay for what is not the cycle (heartbeat, SDO waits
through :meth:`CyclicCodec.recv`/:meth:`CyclicCodec.handle`).
Both paths give the same feedback and counters frame by frame (tests/test_batchio.py).

Either way a frame reaches the codec as ``(can_id, buffer, offset, length)``; ``can_id`` carries the
SocketCAN flags, so an extended, remote or error frame never matches an 11-bit COB-ID of the tables
and is never decoded as a TPDO.  Error frames (CAN_ERR_FLAG; on SocketCAN enabled with
CAN_RAW_ERR_FILTER, :data:`drivers.canerror.ERROR_MASK`) are counted in
:attr:`CyclicCodec.error_frames` and go to ``on_frame`` as :data:`K_BUS_ERROR` with the bus's index.
"""

from __future__ import annotations

import socket
import struct
import time
from copy import deepcopy
from typing import Callable, Sequence

import can
import numpy as np

from drivers.bus import CanPort
from drivers.busload import fd_length
from drivers.canerror import ERROR_MASK
from drivers.canframe import (CAN_ERR_FLAG, CAN_MTU, CAN_RAW_ERR_FILTER, CAN_RAW_FILTER, CANFD_BRS,
                              CANFD_FDF, CANFD_MTU, DATA_OFFSET, FD_HEADER, HEADER, SOL_CAN_RAW,
                              can_id_of, exact_filters, filter_bytes, recv_datagram)
from drivers.errors import BusError
from drivers.settings import PDO_OBJECTS, DriveSettings

# frame kinds (K_BUS_ERROR: a SocketCAN error frame; its "drive" argument is the bus index)
K_TPDO, K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR = 0, 1, 2, 3, 4
_DONTWAIT = socket.MSG_DONTWAIT


class CopyableMessage(can.Message):
    """A ``can.Message`` whose deep copy is cheap.

    python-can's ``virtual`` bus deep-copies every frame it delivers; ``Message.__deepcopy__`` runs
    the full constructor and deep-copies the data through ``copy``'s reduce protocol (about 5 us
    per frame here, 19 frames per cycle).  This one copies the slots directly: the same frame, with
    its own data buffer, so a sender that packs its preallocated frames in place never changes a
    frame already sent.  Used for the frames of the python-can path (SYNC, RPDOs, heartbeat; the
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


class Feedback:
    """Preallocated feedback, overwritten in place by every :meth:`CyclicCodec.collect`."""

    def __init__(self, n: int):
        self.statusword = np.zeros(n, dtype=np.uint16)     #: 0x6041
        self.position_m = np.zeros(n)                      #: 0x6064, m
        self.velocity_m_s = np.full(n, np.nan)             #: 0x606C, m/s (NaN unless mapped)
        self.torque_permille = np.zeros(n, dtype=np.int16)  #: 0x6077 (0 unless mapped)
        self.digital_inputs = np.zeros(n, dtype=np.uint32)  #: 0x60FD (0 unless mapped)
        self.home_switch = np.zeros(n, dtype=bool)         #: 0x60FD bit 2
        self.fresh = np.zeros(n, dtype=bool)               #: the TPDO with 0x6064 arrived this cycle
        self.missed = np.zeros(n, dtype=np.int64)          #: cycles in a row without it


# ---------------------------------------------------------------------- frame ports
class RawFramePort:
    """Frames as SocketCAN structs on a bus's raw socket(s); see the module docstring.

    :param tx: socket ``send(frame)`` writes to; ``rx``: socket ``recv_into`` reads (the same
        socket on SocketCAN).
    :param set_filter_bytes: applies a ``struct can_filter`` array (CAN_RAW_FILTER semantics).
    """

    raw = True

    def __init__(self, name: str, tx: socket.socket, rx: socket.socket,
                 set_filter_bytes: Callable[[bytes], None]):
        self.name = name
        self.tx_socket, self.rx_socket = tx, rx
        self._send = tx.send
        self._recv_into = rx.recv_into
        self._rx = rx
        self._set_filter_bytes = set_filter_bytes
        self.rx_buf = bytearray(CANFD_MTU)

    @classmethod
    def of(cls, port: CanPort) -> "RawFramePort | None":
        """The raw port of ``port``'s bus: python-can ``socketcan`` or ``udp_can``; None for any
        other bus or when the bus is recorded (the recorder takes python-can messages)."""
        if port.recorder is not None:
            return None
        bus = port.bus
        sockets = getattr(bus, "raw_frame_sockets", None)
        if sockets is not None:                         # drivers.udpcan.UdpCanBus
            tx, rx = sockets()
            return cls(port.name, tx, rx, bus.set_can_filter_bytes)
        if type(bus).__name__ == "SocketcanBus" and isinstance(getattr(bus, "socket", None), socket.socket):
            sock = bus.socket
            try:                # every error class but lost arbitration (drivers.canerror)
                sock.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, struct.pack("=I", ERROR_MASK))
            except OSError as exc:
                raise BusError(port.name, f"cannot enable error frames: {exc.strerror or exc}") from exc
            return cls(port.name, sock, sock,
                       lambda data: sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, data))
        return None

    def frame(self, can_id: int, size: int, fd: bool) -> tuple[bytearray, bytearray, int]:
        """A preallocated frame for ``can_id`` with ``size`` data bytes: (frame, buffer to pack
        the data into, offset of the data)."""
        buf = bytearray(CANFD_MTU if fd else CAN_MTU)
        FD_HEADER.pack_into(buf, 0, can_id, size, CANFD_FDF | CANFD_BRS if fd else 0)
        return buf, buf, DATA_OFFSET

    def send(self, frame: bytearray) -> None:
        """:raises BusError: the socket refused the frame (naming the bus and the COB-ID)."""
        try:
            self._send(frame, _DONTWAIT)
        except OSError as exc:
            cid = HEADER.unpack_from(frame)[0]
            raise BusError(self.name, f"send 0x{cid:03X} failed: {exc.strerror or exc}") from exc

    def recv(self, timeout: float):
        """The next frame as ``(can_id, buffer, offset, length)`` (valid until the next call), or
        None when none arrives within ``timeout`` seconds (0: do not wait).

        :raises BusError: the socket failed.
        """
        buf = self.rx_buf
        try:
            n = recv_datagram(self._rx, buf, timeout)
        except (OSError, ValueError) as exc:
            raise BusError(self.name, f"receive failed: {exc}") from exc
        if n is None:
            return None
        cid, length = HEADER.unpack_from(buf)
        if n < CAN_MTU:                      # never from the kernel; a short datagram carries nothing
            length = 0
        elif length > n - DATA_OFFSET:       # a len beyond the datagram: only what arrived
            length = n - DATA_OFFSET
        return cid, buf, DATA_OFFSET, length

    def set_filters(self, cob_ids: Sequence[int]) -> None:
        """Only data frames with these 11-bit COB-IDs reach :meth:`recv`.

        :raises BusError: the socket refused the filters.
        """
        try:
            self._set_filter_bytes(filter_bytes(exact_filters(cob_ids)))
        except (OSError, can.CanError) as exc:
            raise BusError(self.name, f"cannot set the receive filters: {exc}") from exc


class PythonCanFramePort:
    """Frames as python-can messages on a :class:`CanPort` (python-can errors wrapped there)."""

    raw = False

    def __init__(self, port: CanPort):
        self.name = port.name
        self._port = port
        if port.recorder is None:            # straight to the bus (errors wrapped below)
            self._bus_send, self._bus_recv = port.bus.send, port.bus.recv
        else:
            self._bus_send, self._bus_recv = port.send, port.recv

    def frame(self, can_id: int, size: int, fd: bool) -> tuple[CopyableMessage, bytearray, int]:
        msg = CopyableMessage(arbitration_id=can_id, data=bytearray(size), is_extended_id=False,
                              is_fd=fd, bitrate_switch=fd)
        return msg, msg.data, 0

    def send(self, frame: can.Message) -> None:
        try:
            self._bus_send(frame)
        except can.CanError as exc:
            raise BusError(self.name, f"send 0x{frame.arbitration_id:03X} failed: {exc}") from exc

    def recv(self, timeout: float):
        try:
            msg = self._bus_recv(timeout)
        except can.CanError as exc:
            raise BusError(self.name, f"receive failed: {exc}") from exc
        if msg is None:
            return None
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            cid = can_id_of(msg)
        data = msg.data
        return cid, data, 0, len(data)

    def set_filters(self, cob_ids: Sequence[int]) -> None:
        """Nothing: filtering a python-can bus in Python costs every frame (see the module docstring)."""


def frame_port(port: CanPort, raw: bool = True) -> RawFramePort | PythonCanFramePort:
    """The raw port of ``port`` when it has one and ``raw``, else the python-can port."""
    fp = RawFramePort.of(port) if raw else None
    return fp if fp is not None else PythonCanFramePort(port)


# ---------------------------------------------------------------------- the codec
class _Lane:
    """One bus as the codec uses it."""

    def __init__(self, port, fd: bool, index: int):
        self.port = port
        self.index = index
        self.fd = fd
        self.handlers: dict[int, tuple[int, int]] = {}     # can_id -> (kind, drive index)
        self.tpdos: dict[int, tuple] = {}                  # can_id -> (drive, Struct, targets, feedback, slot)
        self.n_feedback = 0
        self.missing = 0                                   # feedback TPDOs (0x6064) not in yet
        self.n_every_sync = 0                              # TPDOs sent on every SYNC
        self.pending = 0                                   # of those, not in yet this cycle
        self.seen: list[int] = []                          # per every-SYNC TPDO: cycle last seen
        self.sync = port.frame(0x080, 0, False)[0]
        self.heartbeat = None


class CyclicCodec:
    """SYNC, RPDOs and TPDOs of ``drives`` on ``ports`` (one per bus, ``drive_port[i]`` is drive
    i's); frames of other kinds go to ``on_frame(kind, drive, can_id, data, timestamp)``.

    The buses with a raw port (:class:`RawFramePort`) take the batched, compiled path of
    :mod:`drivers.batchio` (one ``sendmmsg`` for their RPDOs, ``recvmmsg`` and one compiled decode
    for their TPDOs) unless ``batched`` is False (default :attr:`BATCHED`); the others (python-can
    ports) go frame by frame.  The batched path's kernels are compiled (or loaded from numba's
    cache) and run once here, in the constructor (:func:`drivers.batchio.warm_up`), never in a
    cycle.  Both paths give the same feedback and counters, frame by frame.

    :param master_node_id: the master's heartbeat frame is 0x700 + this, data 0x05 (operational).
    :param receive_timestamps: the batched path's cycle end in one sendmmsg per bus, stale TPDOs
        told by their receive time (module docstring); False: drained before the SYNC.
    """

    BATCHED = True      #: default of ``batched``: raw buses take the batched path

    def __init__(self, drives: Sequence[DriveSettings], ports: Sequence, drive_port: Sequence[int],
                 fds: Sequence[bool], on_frame: Callable[[int, int, int, bytes, float], None],
                 master_node_id: int = 127, *, batched: bool | None = None,
                 receive_timestamps: bool = True):
        self.drives = tuple(drives)
        self.n = n = len(drives)
        self.on_frame = on_frame
        self.feedback = fb = Feedback(n)
        self.lanes = [_Lane(p, fd, k) for k, (p, fd) in enumerate(zip(ports, fds))]
        # stale, bad, error frames first, then the batched path's call results (drivers.batchio)
        self._st = np.zeros(8, dtype=np.int64)
        self._counts = np.zeros((2, n), dtype=np.int64)     # position, velocity counts
        self._pos_counts = self._counts[0]
        self._vel_counts = self._counts[1]
        self._m_per_count = np.array([d.direction / d.counts_per_m for d in drives])
        self._permille_per_n = np.array([d.direction * d.permille_per_n for d in drives])
        self._max_permille = np.array([float(d.max_torque_permille) for d in drives])
        self._torque_f = np.zeros(n)
        self._torque = np.zeros(n, dtype=np.int64)
        self._nan = np.zeros(n, dtype=bool)
        self.last_cw = np.zeros(n, dtype=np.int64)
        self._has_velocity = any(0x606C in p.objects for d in drives for p in d.tpdos)
        self._has_inputs = any(0x60FD in p.objects for d in drives for p in d.tpdos)
        self._din_bit = np.zeros(n, dtype=np.uint32)
        if batched is None:
            batched = self.BATCHED
        batch_lanes = [k for k, lane in enumerate(self.lanes)
                       if batched and isinstance(lane.port, RawFramePort)]
        if batch_lanes and _batch_problem() is not None:      # not Linux LP64, or no numba
            batch_lanes = []
        batch_index = {k: j for j, k in enumerate(batch_lanes)}
        targets_of = {0x6041: fb.statusword, 0x6064: self._pos_counts, 0x606C: self._vel_counts,
                      0x6077: fb.torque_permille, 0x60FD: fb.digital_inputs}
        self._rpdo: list[tuple] = []        # (send, frame, buffer, offset, struct, kinds, drive)
        b_tpdos, b_rpdos = [], []           # the batched buses' PDOs (drivers.batchio.BatchedLanes)
        b_slots = 0
        for i, d in enumerate(drives):
            lane = self.lanes[drive_port[i]]
            b = batch_index.get(drive_port[i])
            nid = d.node_id
            lane.handlers[0x700 + nid] = (K_HEARTBEAT, i)
            lane.handlers[0x080 + nid] = (K_EMCY, i)
            lane.handlers[0x580 + nid] = (K_SDO, i)
            for t in d.tpdos:
                st = struct.Struct("<" + "".join(PDO_OBJECTS[o][0] for o in t.objects))
                feedback = 0x6064 in t.objects
                slot = -1
                if t.every == 1:             # due on every SYNC: the cycle waits for it too
                    slot = lane.n_every_sync
                    lane.n_every_sync += 1
                    lane.seen.append(-1)
                lane.tpdos[d.tpdo_cob_id(t.number)] = (i, st, tuple(targets_of[o] for o in t.objects),
                                                       feedback, slot)
                lane.handlers[d.tpdo_cob_id(t.number)] = (K_TPDO, i)
                lane.n_feedback += feedback
                if b is not None:
                    b_tpdos.append((b, d.tpdo_cob_id(t.number), i, st.size, _offsets(t.objects), feedback,
                                    b_slots if slot >= 0 else -1))
                    b_slots += slot >= 0
            for r in d.rpdos:
                st = struct.Struct("<" + "".join(PDO_OBJECTS[o][0] for o in r.objects))
                size = fd_length(st.size) if lane.fd else st.size
                if b is not None:
                    b_rpdos.append((b, d.rpdo_cob_id(r.number), i, size, _offsets(r.objects)))
                    continue
                frame, buf, off = lane.port.frame(d.rpdo_cob_id(r.number), size, lane.fd)
                kinds = tuple(0 if o == 0x6040 else 1 for o in r.objects)
                self._rpdo.append((lane.port.send, frame, buf, off, st, kinds, i))
        for lane in self.lanes:
            lane.heartbeat, buf, off = lane.port.frame(0x700 + master_node_id, 1, False)
            buf[off] = 0x05
            lane.port.set_filters(list(lane.handlers))
        self._batch = None
        self._batch_lanes = batch_lanes
        self._frame_lanes = [lane for k, lane in enumerate(self.lanes) if k not in batch_index]
        if batch_lanes:
            from drivers.batchio import BatchedLanes

            blanes = [self.lanes[k] for k in batch_lanes]
            self._batch = BatchedLanes(
                [ln.port.name for ln in blanes], [ln.port.tx_socket for ln in blanes],
                [ln.port.rx_socket for ln in blanes], [ln.fd for ln in blanes], n=n, tpdos=b_tpdos,
                rpdos=b_rpdos,
                others=[[c for c, (kind, _) in ln.handlers.items() if kind != K_TPDO] for ln in blanes],
                lane_init=[(ln.n_every_sync, ln.n_feedback) for ln in blanes], feedback=fb,
                counts=self._counts, m_per_count=self._m_per_count,
                permille_per_n=self._permille_per_n, max_permille=self._max_permille,
                last_cw=self.last_cw, torque=self._torque, st=self._st,
                on_other=self._batched_other, has_velocity=self._has_velocity,
                has_inputs=self._has_inputs, stamped=receive_timestamps)
        self._all_batched = self._batch is not None and not self._frame_lanes
        self.cycles = 0

    # ------------------------------------------------------------------ counters
    @property
    def stale_frames(self) -> int:
        """TPDOs that arrived after their cycle's collect."""
        return int(self._st[0])

    @stale_frames.setter
    def stale_frames(self, value: int) -> None:
        self._st[0] = value

    @property
    def bad_frames(self) -> int:
        """TPDOs too short for their mapping."""
        return int(self._st[1])

    @bad_frames.setter
    def bad_frames(self, value: int) -> None:
        self._st[1] = value

    @property
    def error_frames(self) -> int:
        """Error frames (CAN_ERR_FLAG) seen, never decoded."""
        return int(self._st[2])

    @error_frames.setter
    def error_frames(self, value: int) -> None:
        self._st[2] = value

    @property
    def raw(self) -> list[bool]:
        """Per bus: True when the codec reads and writes the raw socket."""
        return [lane.port.raw for lane in self.lanes]

    @property
    def batched(self) -> list[bool]:
        """Per bus: True when the codec takes the batched path (:mod:`drivers.batchio`) there."""
        return [k in self._batch_lanes for k in range(len(self.lanes))]

    # ------------------------------------------------------------------ receiving
    def _tpdo(self, lane: _Lane, entry: tuple, buf, off: int, length: int, stale: bool) -> None:
        i, st, targets, feedback, slot = entry
        if length < st.size:
            self._st[1] += 1
            return
        values = st.unpack_from(buf, off)
        for k in range(len(targets)):
            targets[k][i] = values[k]
        if stale:
            if feedback:
                self._st[0] += 1
            return
        if slot >= 0 and lane.seen[slot] != self.cycles:
            lane.seen[slot] = self.cycles
            lane.pending -= 1
        if feedback and not self.feedback.fresh[i]:
            self.feedback.fresh[i] = True
            lane.missing -= 1

    def _other(self, lane: _Lane, cid: int, buf, off: int, length: int) -> None:
        entry = lane.handlers.get(cid)
        if entry is None:
            if cid & CAN_ERR_FLAG:
                self._st[2] += 1
                self.on_frame(K_BUS_ERROR, lane.index, cid, bytes(buf[off:off + length]), time.time())
            return
        kind, i = entry
        self.on_frame(kind, i, cid, bytes(buf[off:off + length]), time.time())

    def _batched_other(self, b: int, cid: int, data: bytes) -> None:
        """A frame the batched path hands over (heartbeat, EMCY, SDO reply, error frame) of its
        bus ``b``."""
        k = self._batch_lanes[b]
        if cid & CAN_ERR_FLAG:                 # counted in the kernel
            self.on_frame(K_BUS_ERROR, k, cid, data, time.time())
            return
        kind, i = self.lanes[k].handlers[cid]
        self.on_frame(kind, i, cid, data, time.time())

    def handle(self, k: int, frame) -> None:
        """One frame ``(can_id, buffer, offset, length)`` received outside the cycle on bus ``k``
        (a TPDO there is stale: decoded, counted in :attr:`stale_frames`, never fresh)."""
        lane = self.lanes[k]
        cid, buf, off, length = frame
        entry = lane.tpdos.get(cid)
        if entry is not None:
            self._tpdo(lane, entry, buf, off, length, stale=True)
        else:
            self._other(lane, cid, buf, off, length)

    def recv(self, k: int, timeout: float):
        """The next frame of bus ``k`` (see :meth:`RawFramePort.recv`), or None."""
        return self.lanes[k].port.recv(timeout)

    def drain(self) -> int:
        """Handle every frame waiting on every bus without blocking; the number handled."""
        count = self._batch.drain() if self._batch is not None else 0
        for lane in self._frame_lanes:
            recv = lane.port.recv
            tpdos = lane.tpdos
            while True:
                frame = recv(0.0)
                if frame is None:
                    break
                cid, buf, off, length = frame
                entry = tpdos.get(cid)
                if entry is not None:
                    self._tpdo(lane, entry, buf, off, length, stale=True)
                else:
                    self._other(lane, cid, buf, off, length)
                count += 1
        return count

    # ------------------------------------------------------------------ the cycle
    def send_heartbeat(self) -> None:
        for lane in self.lanes:
            lane.port.send(lane.heartbeat)

    def send_sync(self) -> None:
        """SYNC on every bus; from now on the TPDOs due on it are awaited by :meth:`collect`."""
        if self._batch is not None:
            self._batch.send_sync()            # fresh cleared there
        else:
            self.feedback.fresh[:] = False
        for lane in self._frame_lanes:
            lane.missing = lane.n_feedback
            lane.pending = lane.n_every_sync
            lane.port.send(lane.sync)
        self.cycles += 1

    def send_commands(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """RPDOs: controlwords (uint16) and forces in N, as per mille of rated force clipped to
        0x6072 (NaN: 0) and packed as i16."""
        if self._batch is not None:
            self._batch.send_commands(controlword, force_n)     # last_cw and _torque set there
            if not self._rpdo:
                return
        else:
            tq = self._torque_f
            np.multiply(force_n, self._permille_per_n, out=tq)
            nan = np.isnan(tq, out=self._nan)
            if nan.any():                      # NaN -> 0; +-Inf are clipped to 0x6072 below
                tq[nan] = 0.0
            np.clip(tq, -self._max_permille, self._max_permille, out=tq)
            np.rint(tq, out=tq)
            self._torque[:] = tq
            self.last_cw[:] = controlword
        cw, t = self.last_cw.tolist(), self._torque.tolist()
        for send, frame, buf, off, st, kinds, i in self._rpdo:
            if kinds == (0, 1):
                st.pack_into(buf, off, cw[i], t[i])
            elif kinds == (1, 0):
                st.pack_into(buf, off, t[i], cw[i])
            elif kinds == (0,):
                st.pack_into(buf, off, cw[i])
            else:
                st.pack_into(buf, off, t[i])
            send(frame)

    def end_cycle(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """The RPDOs, then the SYNC they apply at.  When every bus is on the batched raw path, one
        compiled call: with receive timestamps one sendmmsg per bus and nothing drained (the next
        :meth:`collect` handles what is queued, stale TPDOs by their receive time), else the
        RPDOs, the drain and the SYNC.  Otherwise :meth:`send_commands`, :meth:`drain` and
        :meth:`send_sync`."""
        if self._all_batched and not self._rpdo:
            self._batch.end_cycle(controlword, force_n)
            self.cycles += 1
            return
        self.send_commands(controlword, force_n)
        self.drain()
        self.send_sync()

    def collect(self, deadline_s: float) -> Feedback:
        """Read the buses until every TPDO due on this SYNC is in or ``deadline_s``
        (``time.monotonic()`` seconds) passes; :attr:`feedback`, updated in place."""
        fb = self.feedback
        if self._all_batched:
            self._batch.collect(deadline_s, self.cycles, True)   # the SI feedback there too
            return fb
        if self._batch is not None:
            self._batch.collect(deadline_s, self.cycles, False)
        monotonic = time.monotonic
        for lane in self._frame_lanes:
            recv = lane.port.recv
            tpdos = lane.tpdos
            while lane.pending > 0 or lane.missing > 0:
                remaining = deadline_s - monotonic()
                frame = recv(remaining if remaining > 0.0 else 0.0)
                if frame is None:
                    break
                cid, buf, off, length = frame
                entry = tpdos.get(cid)
                if entry is not None:
                    self._tpdo(lane, entry, buf, off, length, stale=False)
                else:
                    self._other(lane, cid, buf, off, length)
        np.multiply(self._pos_counts, self._m_per_count, out=fb.position_m)
        if self._has_velocity:
            np.multiply(self._vel_counts, self._m_per_count, out=fb.velocity_m_s)
        if self._has_inputs:
            np.bitwise_and(fb.digital_inputs, 0x4, out=self._din_bit)
            np.not_equal(self._din_bit, 0, out=fb.home_switch)
        fb.missed += 1
        fb.missed[fb.fresh] = 0
        return fb


def _batch_problem() -> str | None:
    """Why the batched path cannot run here (None when it can)."""
    try:
        from drivers.batchio import layout_supported
    except ImportError as exc:                 # numba missing
        return str(exc)
    return layout_supported()


def _offsets(objects: Sequence[int]) -> list[tuple[int, int]]:
    """(object, offset in the PDO's data) of each mapped object, little-endian, packed."""
    out, at = [], 0
    for o in objects:
        out.append((o, at))
        at += struct.calcsize("<" + PDO_OBJECTS[o][0])
    return out


__all__ = ["CyclicCodec", "Feedback", "CopyableMessage", "RawFramePort", "PythonCanFramePort",
           "frame_port", "K_TPDO", "K_HEARTBEAT", "K_EMCY", "K_SDO", "K_BUS_ERROR"]
