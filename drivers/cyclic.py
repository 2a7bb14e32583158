"""The cyclic codec: SYNC and RPDOs out, TPDOs in, on the frame ports of :mod:`drivers.frameports`.

:class:`CyclicCodec` keeps its drives' PDOs as the tables of :mod:`drivers.batchio` and decodes,
counts and packs with its kernels, whatever moves the frames: one implementation of every rule
(a TPDO's objects into :class:`Feedback`, the stale, bad and error frame counters, the TPDOs
still due on a SYNC, force to per mille of rated force, the RPDO bytes, the feedback in SI
units) for both ways a bus is driven:

- a bus with a raw port (:class:`drivers.frameports.RawFramePort`) takes the batched, compiled
  path (default :attr:`CyclicCodec.BATCHED`; per codec ``batched=``,
  :class:`drivers.batchio.BatchedLanes`): the RPDOs of a bus packed into one buffer and sent with
  one ``sendmmsg``, its TPDOs read with ``recvmmsg`` and decoded through a ``can_id`` table, the
  syscalls made from inside the kernels.  There the kernel stamps every frame it receives
  (SO_TIMESTAMPNS), so the cycle's end (:meth:`CyclicCodec.end_cycle`) is one ``sendmmsg`` per bus
  of its RPDOs and its SYNC, with nothing drained before the SYNC: a TPDO received before its bus's
  SYNC was sent is stale when the next ``collect`` reads it, as the drain would have counted it
  (``receive_timestamps=False``, or a socket that gives none: RPDOs, drain, SYNC, three calls);
- any other bus (python-can ports; raw ports with ``batched=False``) goes frame by frame: the
  port sends and receives, and each frame, SYNC, set of commands and the feedback is one call of
  the same kernels (:class:`drivers.batchio.FrameLanes`).

The port's per-frame ``send``/``recv`` stay for what is not the cycle (heartbeat, SDO waits through
:meth:`CyclicCodec.recv`/:meth:`CyclicCodec.handle`).  Both paths give the same feedback and
counters frame by frame (tests/test_batchio.py), and they are held to the reference decode of
``tests/oracles/drivers_cyclic.py``.

A frame reaches the codec as ``(can_id, buffer, offset, length)``; ``can_id`` carries the SocketCAN
flags, so an extended, remote or error frame never matches an 11-bit COB-ID of the tables and is
never decoded as a TPDO.  Error frames (CAN_ERR_FLAG; on SocketCAN enabled with
CAN_RAW_ERR_FILTER, :data:`drivers.canerror.ERROR_MASK`) are counted in
:attr:`CyclicCodec.error_frames` and go to ``on_frame`` as :data:`K_BUS_ERROR` with the bus's index.
"""

from __future__ import annotations

import struct
import time
from typing import Callable, Sequence

import numpy as np

from drivers.busload import fd_length
from drivers.canframe import CAN_ERR_FLAG
from drivers.frameports import RawFramePort
from drivers.settings import PDO_OBJECTS, DriveSettings, extra_columns

# frame kinds (K_BUS_ERROR: a SocketCAN error frame; its "drive" argument is the bus index)
K_TPDO, K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR = 0, 1, 2, 3, 4


class Feedback:
    """Preallocated feedback, overwritten in place by every :meth:`CyclicCodec.collect`."""

    def __init__(self, n: int, n_extras: int = 0):
        self.statusword = np.zeros(n, dtype=np.uint16)     #: 0x6041
        self.position_m = np.zeros(n)                      #: 0x6064, m
        self.velocity_m_s = np.full(n, np.nan)             #: 0x606C, m/s (NaN unless mapped)
        self.torque_permille = np.zeros(n, dtype=np.int16)  #: 0x6077 (0 unless mapped)
        self.digital_inputs = np.zeros(n, dtype=np.uint32)  #: 0x60FD (0 unless mapped)
        self.home_switch = np.zeros(n, dtype=bool)         #: 0x60FD's home switch bit (drives.*.home_switch)
        self.fresh = np.zeros(n, dtype=bool)               #: the TPDO with 0x6064 arrived this cycle
        self.missed = np.zeros(n, dtype=np.int64)          #: cycles in a row without it
        #: the extra TPDO objects' latest values (drivers.settings.extra_columns: which, in order),
        #: float64: integer types exactly, REAL32 widened; NaN until the first TPDO with it.  One
        #: element at least (the kernels' array); :attr:`n_extras` of them are objects
        self.extras = np.full(max(n_extras, 1), np.nan)
        self.n_extras = n_extras


class _Lane:
    """One bus as the codec uses it."""

    def __init__(self, port, fd: bool, index: int):
        self.port = port
        self.index = index
        self.fd = fd
        self.handlers: dict[int, tuple[int, int]] = {}     # can_id -> (kind, drive index)
        self.n_feedback = 0                                # TPDOs mapping 0x6064
        self.n_every_sync = 0                              # TPDOs sent on every SYNC
        self.tables = None                                 # its BatchedLanes or FrameLanes
        self.at = 0                                        # its index there
        self.sync = port.frame(0x080, 0, False)[0]
        self.heartbeat = None


class _Group:
    """The PDOs of the buses that share one set of tables (batched, or frame by frame)."""

    def __init__(self):
        self.lanes: list[_Lane] = []
        self.tpdos: list[tuple] = []
        self.rpdos: list[tuple] = []
        self.slots = 0

    def tables(self) -> dict:
        return dict(tpdos=self.tpdos, rpdos=self.rpdos,
                    others=[[c for c, (kind, _) in ln.handlers.items() if kind != K_TPDO]
                            for ln in self.lanes],
                    lane_init=[(ln.n_every_sync, ln.n_feedback) for ln in self.lanes])


class CyclicCodec:
    """SYNC, RPDOs and TPDOs of ``drives`` on ``ports`` (one per bus, ``drive_port[i]`` is drive
    i's); frames of other kinds go to ``on_frame(kind, drive, can_id, data, timestamp)``.

    The buses with a raw port (:class:`drivers.frameports.RawFramePort`) take the batched,
    compiled path of :mod:`drivers.batchio` (one ``sendmmsg`` for their RPDOs, ``recvmmsg`` and one compiled decode
    for their TPDOs) unless ``batched`` is False (default :attr:`BATCHED`); the others (python-can
    ports) go frame by frame through the same kernels.  The kernels are compiled (or loaded from
    numba's cache) and run once here, in the constructor (:func:`drivers.batchio.warm_up`), never
    in a cycle.  Both paths give the same feedback and counters, frame by frame.

    :param master_node_id: the master's heartbeat frame is 0x700 + this, data 0x05 (operational).
    :param receive_timestamps: the batched path's cycle end in one sendmmsg per bus, stale TPDOs
        told by their receive time (module docstring); False: drained before the SYNC.
    """

    BATCHED = True      #: default of ``batched``: raw buses take the batched path

    def __init__(self, drives: Sequence[DriveSettings], ports: Sequence, drive_port: Sequence[int],
                 fds: Sequence[bool], on_frame: Callable[[int, int, int, bytes, float], None],
                 master_node_id: int = 127, *, batched: bool | None = None,
                 receive_timestamps: bool = True):
        # numba loads here, when a codec is built, never at import: the cycle process sets numba's
        # cache directory first (arrowd.control.configure_cache)
        from drivers.batchio import F_HAND_OVER, BatchedLanes, FrameLanes, layout_supported

        self._hand_over_code = F_HAND_OVER      # take()'s answer for a frame Python handles
        self.drives = tuple(drives)
        self.n = n = len(drives)
        self.on_frame = on_frame
        #: the extra TPDO objects (drivers.settings.extra_columns), their values in feedback.extras
        self.extra_columns = extra_columns(self.drives)
        self.feedback = fb = Feedback(n, len(self.extra_columns))
        xslot = 0
        self.lanes = [_Lane(p, fd, k)
                      for k, (p, fd) in enumerate(zip(ports, fds, strict=False))]
        # stale, bad, error frames first, then the batched path's call results (drivers.batchio)
        self._st = np.zeros(8, dtype=np.int64)
        self._counts = np.zeros((2, n), dtype=np.int64)     # position, velocity counts
        self._m_per_count = np.array([d.direction / d.counts_per_m for d in drives])
        self._permille_per_n = np.array([d.direction * d.permille_per_n for d in drives])
        self._max_permille = np.array([float(d.max_torque_permille) for d in drives])
        self._torque = np.zeros(n, dtype=np.int64)
        self.last_cw = np.zeros(n, dtype=np.int64)
        self._has_velocity = any(0x606C in p.objects for d in drives for p in d.tpdos)
        self._has_inputs = any(0x60FD in p.objects for d in drives for p in d.tpdos)
        #: the home switch in 0x60FD: per drive its bit's mask, then the bits active low
        self._home_bits = np.array([d.home_switch_mask for d in drives] + [d.home_switch_invert for d in drives],
                                   dtype=np.uint32)
        if batched is None:
            batched = self.BATCHED
        batch, frames = _Group(), _Group()
        batched = batched and layout_supported() is None         # Linux LP64
        for lane in self.lanes:
            group = batch if batched and isinstance(lane.port, RawFramePort) else frames
            lane.at = len(group.lanes)
            group.lanes.append(lane)
        self._rpdo: list[tuple] = []        # the frame path's RPDOs: send, frame, buffer, offset, size
        for i, d in enumerate(drives):
            lane = self.lanes[drive_port[i]]
            group = batch if lane in batch.lanes else frames
            nid = d.node_id
            lane.handlers[0x700 + nid] = (K_HEARTBEAT, i)
            lane.handlers[0x080 + nid] = (K_EMCY, i)
            lane.handlers[0x580 + nid] = (K_SDO, i)
            for t in d.tpdos:
                size = t.size
                feedback = 0x6064 in t.objects
                slot = -1
                if t.every == 1:             # due on every SYNC: the cycle waits for it too
                    slot = group.slots
                    group.slots += 1
                    lane.n_every_sync += 1
                objects = []
                for obj, off in _offsets(t, t.objects):
                    if obj in PDO_OBJECTS:
                        objects.append((obj, off))
                    else:                    # an extra: decoded into feedback.extras
                        objects.append((obj, off, t.code(obj), xslot))
                        xslot += 1
                group.tpdos.append((lane.at, d.tpdo_cob_id(t.number), i, size, objects, feedback, slot))
                lane.handlers[d.tpdo_cob_id(t.number)] = (K_TPDO, i)
                lane.n_feedback += feedback
            for r in d.rpdos:                # the extras' constants in the data once, here
                size = fd_length(r.size) if lane.fd else r.size
                own = [(o, off) for o, off in _offsets(r, r.objects) if o in PDO_OBJECTS]
                group.rpdos.append((lane.at, d.rpdo_cob_id(r.number), i, size, own, r.constant_data()))
                if group is frames:
                    frame, buf, off = lane.port.frame(d.rpdo_cob_id(r.number), size, lane.fd)
                    self._rpdo.append((lane.port.send, frame, buf, off, size))
        for lane in self.lanes:
            lane.heartbeat, buf, off = lane.port.frame(0x700 + master_node_id, 1, False)
            buf[off] = 0x05
            lane.port.set_filters(list(lane.handlers))
        arrays = dict(n=n, feedback=fb, counts=self._counts, m_per_count=self._m_per_count,
                      permille_per_n=self._permille_per_n, max_permille=self._max_permille,
                      last_cw=self.last_cw, torque=self._torque, st=self._st,
                      has_velocity=self._has_velocity, has_inputs=self._has_inputs,
                      home_bits=self._home_bits, extras=fb.extras)
        self._batch = self._frames = None
        if batch.lanes:
            self._batch = BatchedLanes(
                [ln.port.name for ln in batch.lanes], [ln.port.tx_socket for ln in batch.lanes],
                [ln.port.rx_socket for ln in batch.lanes], [ln.fd for ln in batch.lanes],
                **batch.tables(), **arrays, on_other=self._batched_other,
                stamped=receive_timestamps)
        if frames.lanes:
            self._frames = FrameLanes([ln.port.name for ln in frames.lanes],
                                      [ln.fd for ln in frames.lanes], **frames.tables(), **arrays)
            #: per frame-path RPDO, where the kernel packed its data
            self._rpdo = [(*r, at)
                          for r, at in zip(self._rpdo, self._frames.rpdo_data, strict=True)]
            self._tx_data = memoryview(self._frames.tx_frames)
        for group, tables in ((batch, self._batch), (frames, self._frames)):
            for ln in group.lanes:
                ln.tables = tables
        self._batch_lanes = [ln.index for ln in batch.lanes]
        self._frame_lanes = frames.lanes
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
    def _take(self, lane: _Lane, frame, stale: bool) -> None:
        """One frame received by Python: through the kernels; a frame for Python to ``on_frame``."""
        cid, buf, off, length = frame
        taken = lane.tables.take(lane.at, cid, buf, off, length, stale, self.cycles)
        if taken == self._hand_over_code:
            self._hand_over(lane.index, cid, bytes(buf[off:off + length]))

    def _hand_over(self, k: int, cid: int, data: bytes) -> None:
        """A frame the kernels leave for Python (heartbeat, EMCY, SDO reply; an error frame, counted
        there) of bus ``k``."""
        if cid & CAN_ERR_FLAG:
            self.on_frame(K_BUS_ERROR, k, cid, data, time.time())
            return
        kind, i = self.lanes[k].handlers[cid]
        self.on_frame(kind, i, cid, data, time.time())

    def _batched_other(self, b: int, cid: int, data: bytes) -> None:
        """:meth:`_hand_over` of the batched path's bus ``b``."""
        self._hand_over(self._batch_lanes[b], cid, data)

    def handle(self, k: int, frame) -> None:
        """One frame ``(can_id, buffer, offset, length)`` received outside the cycle on bus ``k``
        (a TPDO there is stale: decoded, counted in :attr:`stale_frames`, never fresh)."""
        self._take(self.lanes[k], frame, True)

    def recv(self, k: int, timeout: float):
        """The next frame of bus ``k`` (:meth:`drivers.frameports.RawFramePort.recv`), or None."""
        return self.lanes[k].port.recv(timeout)

    def drain(self) -> int:
        """Handle every frame waiting on every bus without blocking; the number handled."""
        count = self._batch.drain() if self._batch is not None else 0
        for lane in self._frame_lanes:
            recv = lane.port.recv
            while True:
                frame = recv(0.0)
                if frame is None:
                    break
                self._take(lane, frame, True)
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
        if self._frames is not None:
            self._frames.arm(self._batch is None)
        for lane in self._frame_lanes:
            lane.port.send(lane.sync)
        self.cycles += 1

    def send_commands(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """RPDOs: controlwords (uint16) and forces in N, as per mille of rated force clipped to
        0x6072 (NaN: 0) and packed as i16."""
        if self._batch is not None:
            self._batch.send_commands(controlword, force_n)     # last_cw and _torque set there
        if self._frames is None:
            return
        self._frames.pack(controlword, force_n)
        data = self._tx_data
        for send, frame, buf, off, size, at in self._rpdo:
            buf[off:off + size] = data[at:at + size]
            send(frame)

    def end_cycle(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        """The RPDOs, then the SYNC they apply at.  When every bus is on the batched raw path, one
        compiled call: with receive timestamps one sendmmsg per bus and nothing drained (the next
        :meth:`collect` handles what is queued, stale TPDOs by their receive time), else the
        RPDOs, the drain and the SYNC.  Otherwise :meth:`send_commands`, :meth:`drain` and
        :meth:`send_sync`."""
        if self._all_batched:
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
        frames = self._frames
        if frames is None:
            return fb
        monotonic, take, due, cycle = time.monotonic, frames.take, frames.due, self.cycles
        hand_over = self._hand_over_code
        for lane in self._frame_lanes:
            recv, j = lane.port.recv, lane.at
            while due(j):
                remaining = deadline_s - monotonic()
                frame = recv(remaining if remaining > 0.0 else 0.0)
                if frame is None:
                    break
                cid, buf, off, length = frame
                if take(j, cid, buf, off, length, False, cycle) == hand_over:
                    self._hand_over(lane.index, cid, bytes(buf[off:off + length]))
        frames.finish()
        return fb


def _offsets(pdo, objects: Sequence[int]) -> list[tuple[int, int]]:
    """(object, offset in the PDO's data) of each mapped object of ``pdo``, little-endian, packed."""
    out, at = [], 0
    for o in objects:
        out.append((o, at))
        at += struct.calcsize("<" + pdo.code(o))
    return out


__all__ = ["CyclicCodec", "Feedback", "K_TPDO", "K_HEARTBEAT", "K_EMCY", "K_SDO", "K_BUS_ERROR"]
