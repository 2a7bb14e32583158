"""The cyclic codec's rules written plainly, as the reference the kernels of drivers.batchio are
held to (tests/test_batchio.py): a TPDO's objects unpacked with ``struct`` into the feedback, the
stale, bad and error frame counters, the TPDOs still due on a SYNC, force to per mille of rated
force with numpy, the RPDO bytes packed with ``struct``, the feedback in SI units.

:class:`ReferenceCodec` takes SocketCAN datagrams per bus as a socket would hold them, and does
per bus what the codec does frame by frame: read while TPDOs are due (``collect``), read
everything as stale (``drain``), and hands the frames for Python to a list of events.
"""

from __future__ import annotations

import struct
from collections import deque
from typing import Sequence

import numpy as np

from drivers.busload import fd_length
from drivers.canframe import CAN_ERR_FLAG, CAN_MTU, DATA_OFFSET, HEADER
from drivers.cyclic import K_BUS_ERROR, K_EMCY, K_HEARTBEAT, K_SDO, K_TPDO
from drivers.settings import DriveSettings

TARGETS = {0x6041: "statusword", 0x6064: "position", 0x606C: "velocity", 0x6077: "torque_permille",
           0x60FD: "digital_inputs"}


def datagram_fields(datagram: bytes) -> tuple[int, bytes]:
    """(can_id with its flags, the data that arrived) of one SocketCAN datagram: a datagram shorter
    than a classic frame carries nothing; a length beyond the datagram only what arrived."""
    if len(datagram) < HEADER.size:
        return 0, b""
    cid, length = HEADER.unpack_from(datagram)
    if len(datagram) < CAN_MTU:
        length = 0
    length = min(length, len(datagram) - DATA_OFFSET)
    return cid, datagram[DATA_OFFSET:DATA_OFFSET + length]


def torque_permille(force_n, permille_per_n: np.ndarray, max_permille: np.ndarray) -> np.ndarray:
    """Force in N -> per mille of rated force: NaN 0, clipped to 0x6072 (+-Inf too), rounded half
    to even, as int64."""
    t = np.asarray(force_n, dtype=float) * permille_per_n
    t[np.isnan(t)] = 0.0
    return np.rint(np.clip(t, -max_permille, max_permille)).astype(np.int64)


class ReferenceCodec:
    """The drives' PDOs on ``n_buses`` buses (``drive_bus[i]``: drive i's), frame by frame."""

    def __init__(self, drives: Sequence[DriveSettings], drive_bus: Sequence[int],
                 fds: Sequence[bool]):
        n = len(drives)
        self.n = n
        self.queues = [deque() for _ in fds]
        #: per bus, can_id -> (drive, Struct, objects, feedback, every SYNC)
        self.tpdos: list[dict] = [{} for _ in fds]
        self.handlers: list[dict] = [{} for _ in fds]    # can_id -> (kind, drive)
        self.rpdos: list[tuple] = []                     # (can_id, drive, Struct, objects, size, {extra: value})
        self.every_sync = [0] * len(fds)
        self.n_feedback = [0] * len(fds)
        for i, d in enumerate(drives):
            k = drive_bus[i]
            nid = d.node_id
            self.handlers[k].update({0x700 + nid: (K_HEARTBEAT, i), 0x080 + nid: (K_EMCY, i),
                                     0x580 + nid: (K_SDO, i)})
            for t in d.tpdos:
                st = struct.Struct("<" + "".join(t.code(o) for o in t.objects))
                cid = d.tpdo_cob_id(t.number)
                self.tpdos[k][cid] = (i, st, t.objects, 0x6064 in t.objects, t.every == 1)
                self.handlers[k][cid] = (K_TPDO, i)
                self.every_sync[k] += t.every == 1
                self.n_feedback[k] += 0x6064 in t.objects
            for r in d.rpdos:
                st = struct.Struct("<" + "".join(r.code(o) for o in r.objects))
                size = fd_length(st.size) if fds[k] else st.size
                self.rpdos.append((d.rpdo_cob_id(r.number), i, st, r.objects, size, dict(r.values)))
        self.m_per_count = np.array([d.direction / d.counts_per_m for d in drives])
        self.permille_per_n = np.array([d.direction * d.permille_per_n for d in drives])
        self.max_permille = np.array([float(d.max_torque_permille) for d in drives])
        self.statusword = np.zeros(n, dtype=np.int64)
        self.position = np.zeros(n, dtype=np.int64)
        self.velocity = np.zeros(n, dtype=np.int64)
        self.torque_permille = np.zeros(n, dtype=np.int64)
        self.digital_inputs = np.zeros(n, dtype=np.int64)
        self.position_m = np.zeros(n)
        self.velocity_m_s = np.full(n, np.nan)
        self.home_switch = np.zeros(n, dtype=bool)
        self.fresh = np.zeros(n, dtype=bool)
        self.missed = np.zeros(n, dtype=np.int64)
        self.has_velocity = any(0x606C in t.objects for d in drives for t in d.tpdos)
        self.has_inputs = any(0x60FD in t.objects for d in drives for t in d.tpdos)
        #: the extra objects' values by (drive, object), as struct unpacks them (ints, REAL32 widened)
        self.extras: dict[tuple[int, int], float] = {}
        self.stale = self.bad = self.error = 0
        self.cycles = 0
        self.last_cw = np.zeros(n, dtype=np.int64)
        self.torque = np.zeros(n, dtype=np.int64)
        self.events: list[tuple] = []
        self.seen: list[set] = [set() for _ in fds]
        self.pending = [0] * len(fds)
        self.missing = [0] * len(fds)

    # ---------------------------------------------------------------- frames
    def take(self, k: int, datagram: bytes, stale: bool) -> None:
        cid, data = datagram_fields(datagram)
        entry = self.tpdos[k].get(cid)
        if entry is None:
            handler = self.handlers[k].get(cid)
            if handler is not None:
                self.events.append((handler[0], handler[1], cid, data))
            elif cid & CAN_ERR_FLAG:
                self.error += 1
                self.events.append((K_BUS_ERROR, k, cid, data))
            return
        i, st, objects, feedback, every = entry
        if len(data) < st.size:
            self.bad += 1
            return
        for obj, value in zip(objects, st.unpack_from(data), strict=True):
            if obj in TARGETS:
                getattr(self, TARGETS[obj])[i] = value
            else:
                self.extras[i, obj] = float(value)
        if stale:
            self.stale += feedback
            return
        if every and cid not in self.seen[k]:
            self.seen[k].add(cid)
            self.pending[k] -= 1
        if feedback and not self.fresh[i]:
            self.fresh[i] = True
            self.missing[k] -= 1

    def drain(self) -> None:
        for k, q in enumerate(self.queues):
            while q:
                self.take(k, q.popleft(), True)

    def sync(self) -> None:
        self.fresh[:] = False
        for k in range(len(self.queues)):
            self.seen[k] = set()
            self.pending[k], self.missing[k] = self.every_sync[k], self.n_feedback[k]
        self.cycles += 1

    def collect(self) -> None:
        for k, q in enumerate(self.queues):
            while (self.pending[k] > 0 or self.missing[k] > 0) and q:
                self.take(k, q.popleft(), False)
        self.position_m[:] = self.position * self.m_per_count
        if self.has_velocity:
            self.velocity_m_s[:] = self.velocity * self.m_per_count
        if self.has_inputs:
            self.home_switch[:] = (self.digital_inputs & 0x4) != 0
        self.missed += 1
        self.missed[self.fresh] = 0

    # ---------------------------------------------------------------- commands
    def commands(self, controlword, force_n) -> dict[int, bytes]:
        """The RPDOs' data by COB-ID."""
        self.torque[:] = torque_permille(force_n, self.permille_per_n, self.max_permille)
        self.last_cw[:] = np.asarray(controlword, dtype=np.int64) & 0xFFFF
        out = {}
        for cid, i, st, objects, size, constants in self.rpdos:
            values = [int(self.last_cw[i]) if o == 0x6040 else int(self.torque[i]) if o == 0x6071
                      else constants[o] for o in objects]
            out[cid] = st.pack(*values).ljust(size, b"\0")
        return out
