"""The raw buses of a cyclic codec on the batched path (:class:`BatchedLanes`): their buffers, PDO
tables and context, allocated once; each cycle operation one call of a kernel of
:mod:`drivers.batchio.kernels`, the frames the kernels leave for Python handed over.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

import numpy as np

from drivers.batchio.abi import (C_E, C_HAS_INPUTS, C_HAS_VELOCITY, C_K, C_L, C_N, C_R, C_S,
                                 C_SIZE, C_STAMPED, C_TX_BYTES, CONTEXT_ARRAYS, DONE, E_COLS,
                                 E_DRIVE, E_FEEDBACK, E_NOBJ, E_OBJ, E_SIZE, E_SLOT, FAILED,
                                 FAILED_COMMANDS, FAILED_DRAIN, FAILED_SYNC, IOVEC, LUT_NONE,
                                 LUT_OTHER, MMSGHDR, MMSGHDR_WORDS, MSG_LEN_WORD, OTHERS, R_COLS,
                                 R_DATA, R_DRIVE, R_NOBJ, R_OBJ, RPDO_KIND, RX_ROWS, ST_ERRNO,
                                 ST_HANDLED, ST_INDEX, ST_LANE, ST_NOTHER, ST_SIZE, TPDO_KIND,
                                 layout_supported)
from drivers.batchio.kernels import (SIGNATURES, collect_kernel, commands_kernel, drain_kernel,
                                     end_cycle_kernel, sync_kernel)
from drivers.canframe import CAN_MTU, CANFD_BRS, CANFD_FDF, CANFD_MTU, DATA_OFFSET, FD_HEADER
from drivers.errors import BusError
from drivers.syscalls import CONTROLLEN, SO_TIMESTAMPNS, SOL_SOCKET

_warm = False


def warm_up() -> float:
    """Compile (or load from numba's cache) each kernel for its one signature, disable further
    compilation (another argument type raises TypeError instead of compiling in a cycle) and run
    each once on dummy buses (fd -1: every call fails with EBADF, nothing is sent).  Seconds taken;
    a second call costs nothing."""
    t0 = time.perf_counter()
    global _warm
    if _warm:
        return 0.0
    for kernel, sig in SIGNATURES.items():
        if not kernel.signatures:
            kernel.compile(sig)
            kernel.disable_compile()
    dummy = BatchedLanes(["warm-up"], [_NoSocket()], [_NoSocket()], [False], n=1,
                         tpdos=[(0, 0x181, 0, 6, [(0x6041, 0), (0x6064, 2)], True, 0)],
                         rpdos=[(0, 0x201, 0, 4, [(0x6040, 0), (0x6071, 2)])], others=[[0x701]],
                         lane_init=[(1, 1)], feedback=_DummyFeedback(1), counts=np.zeros((2, 1), np.int64),
                         m_per_count=np.ones(1), permille_per_n=np.ones(1), max_permille=np.ones(1),
                         last_cw=np.zeros(1, np.int64), torque=np.zeros(1, np.int64),
                         st=np.zeros(ST_SIZE, np.int64), on_other=lambda *a: None, warm=False,
                         stamped=False)

    def stamped_end_cycle():                     # the timestamped branch of both kernels too
        dummy.ctx[C_STAMPED] = 1
        dummy.collect(0.0, 1, True)
        dummy.end_cycle(np.zeros(1, np.uint16), np.zeros(1))

    for call in (dummy.send_sync, lambda: dummy.send_commands(np.zeros(1, np.uint16), np.zeros(1)),
                 lambda: dummy.collect(0.0, 1, True), dummy.drain,
                 lambda: dummy.end_cycle(np.zeros(1, np.uint16), np.zeros(1)), stamped_end_cycle):
        try:
            call()
        except BusError:
            pass
    _warm = True
    return time.perf_counter() - t0


class _NoSocket:
    def fileno(self) -> int:
        return -1


class _DummyFeedback:
    def __init__(self, n: int):
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.position_m = np.zeros(n)
        self.velocity_m_s = np.zeros(n)
        self.torque_permille = np.zeros(n, dtype=np.int16)
        self.digital_inputs = np.zeros(n, dtype=np.uint32)
        self.home_switch = np.zeros(n, dtype=bool)
        self.fresh = np.zeros(n, dtype=bool)
        self.missed = np.zeros(n, dtype=np.int64)


# ---------------------------------------------------------------------- the buses


def _timestamps_on(sock) -> bool:
    """Ask the kernel to stamp every frame ``sock`` receives (SO_TIMESTAMPNS); False when it
    cannot (the cycle's end then drains before its SYNC)."""
    try:
        sock.setsockopt(SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return sock.getsockopt(SOL_SOCKET, SO_TIMESTAMPNS) == 1
    except OSError:
        return False


class BatchedLanes:
    """The raw buses of a codec, with their preallocated buffers and tables.

    :param names: bus names (for :class:`BusError`); ``tx``/``rx``: per bus the sending and the
        receiving socket (their ``fileno()`` is read at every call: a closed socket fails with
        EBADF, never writes to a reused descriptor).
    :param tpdos: ``(bus, cob_id, drive, size, [(object, offset)], feedback, slot)`` per TPDO.
    :param rpdos: ``(bus, cob_id, drive, size, [(object, offset)])`` per RPDO, buses in order.
    :param others: per bus the COB-IDs that go to ``on_other(bus, can_id, data)`` (heartbeat,
        EMCY, SDO reply).
    :param lane_init: per bus (TPDOs on every SYNC, TPDOs mapping 0x6064).
    :param stamped: receive timestamps where the sockets give them (False: the cycle's end
        drains before its SYNC, as on a socket without them).
    :param feedback: the codec's :class:`drivers.cyclic.Feedback`; ``counts``: (2, n) int64,
        position and velocity counts; ``st``: the status array (codec counters first).
    """

    def __init__(self, names: Sequence[str], tx: Sequence, rx: Sequence, fds: Sequence[bool], *,
                 n: int, tpdos, rpdos, others, lane_init, feedback, counts: np.ndarray,
                 m_per_count: np.ndarray, permille_per_n: np.ndarray, max_permille: np.ndarray,
                 last_cw: np.ndarray, torque: np.ndarray, st: np.ndarray,
                 on_other: Callable[[int, int, bytes], None], has_velocity: bool = False,
                 has_inputs: bool = False, warm: bool = True, stamped: bool = True):
        problem = layout_supported()
        if problem:
            raise RuntimeError(f"the batched raw path cannot run here: {problem}")
        if warm:
            warm_up()
        self._sync_k, self._commands_k = sync_kernel, commands_kernel
        self._collect_k, self._drain_k = collect_kernel, drain_kernel
        self._end_cycle_k = end_cycle_kernel
        self.names = list(names)
        self.L = L = len(names)
        self._tx, self._rx = list(tx), list(rx)
        self._tx_fds = np.full(L, -1, dtype=np.int64)
        self._rx_fds = np.full(L, -1, dtype=np.int64)
        self.on_other = on_other
        # ---- SYNC
        self.lane_init = np.array(lane_init, dtype=np.int64).reshape(L, 2)
        self.lane_state = np.zeros((L, 2), dtype=np.int64)
        # ---- RPDOs and SYNC: one contiguous buffer, per bus a run of 16- or 72-byte RPDO rows
        # and then its 16-byte SYNC row (sent with them when the cycle ends: end_cycle_kernel)
        rpdos = sorted(rpdos, key=lambda r: r[0])
        R = len(rpdos)
        self.lane_first = np.zeros(L + 1, dtype=np.int64)        #: a bus's first row (its SYNC: the next bus's - 1)
        rows: list[tuple[int, int, int, tuple | None]] = []      # (lane, cob_id, size, rpdo)
        for lane in range(L):
            self.lane_first[lane] = len(rows)
            rows += [(lane, r[1], CANFD_MTU if fds[lane] else CAN_MTU, r) for r in rpdos if r[0] == lane]
            rows.append((lane, 0x080, CAN_MTU, None))
        self.lane_first[L] = len(rows)
        self.tx_frames = np.zeros(sum(r[2] for r in rows), dtype=np.uint8)
        self.rtab = np.zeros((R, R_COLS), dtype=np.int64)
        self.tx_hdr = np.zeros(len(rows), dtype=MMSGHDR)
        self.tx_iov = np.zeros(len(rows), dtype=IOVEC)
        base = self.tx_frames.ctypes.data
        at = j = 0
        for row, (lane, cob_id, mtu, rpdo) in enumerate(rows):
            if rpdo is None:
                FD_HEADER.pack_into(self.tx_frames, at, cob_id, 0, 0)
            else:
                _, _, drive, size, objects = rpdo
                FD_HEADER.pack_into(self.tx_frames, at, cob_id, size, CANFD_FDF | CANFD_BRS if fds[lane] else 0)
                self.rtab[j, R_DRIVE], self.rtab[j, R_DATA], self.rtab[j, R_NOBJ] = (
                    drive, at + DATA_OFFSET, len(objects))
                for q, (obj, off) in enumerate(objects):
                    self.rtab[j, R_OBJ + 2 * q] = RPDO_KIND[obj]
                    self.rtab[j, R_OBJ + 2 * q + 1] = off
                j += 1
            self.tx_iov[row] = (base + at, mtu)
            at += mtu
        self.tx_hdr["msg_iov"] = self.tx_iov.ctypes.data + np.arange(len(self.tx_iov), dtype=np.uint64) * 16
        self.tx_hdr["msg_iovlen"] = 1
        self.tx_hdr32 = self.tx_hdr.view(np.uint32)
        self.sync_ns = np.zeros(L, dtype=np.int64)
        # ---- TPDOs: (K, 72) receive rows, lookup tables, entries
        K = RX_ROWS
        self.rx = np.zeros((K, CANFD_MTU), dtype=np.uint8)
        self.rx_iov = np.zeros(K, dtype=IOVEC)
        self.rx_iov["iov_base"] = self.rx.ctypes.data + np.arange(K, dtype=np.uint64) * CANFD_MTU
        self.rx_iov["iov_len"] = CANFD_MTU
        self.rx_hdr = np.zeros(K, dtype=MMSGHDR)
        self.rx_hdr["msg_iov"] = self.rx_iov.ctypes.data + np.arange(K, dtype=np.uint64) * 16
        self.rx_hdr["msg_iovlen"] = 1
        self.rx_ctl = np.zeros((K, CONTROLLEN // 8), dtype=np.int64)
        self.rx_hdr["msg_control"] = self.rx_ctl.ctypes.data + np.arange(K, dtype=np.uint64) * CONTROLLEN
        self.rx_hdr["msg_controllen"] = CONTROLLEN
        self.rx_hdr32 = self.rx_hdr.view(np.uint32)
        #: the kernel stamps every frame it receives on these sockets (SO_TIMESTAMPNS), so the cycle's
        #: end sends RPDOs and SYNC in one sendmmsg and drains nothing (end_cycle_kernel)
        self.stamped = stamped and all(_timestamps_on(sock) for sock in self._rx)
        self.lut = np.full((L, 0x800), LUT_NONE, dtype=np.int64)
        for lane, ids in enumerate(others):
            for cid in ids:
                self.lut[lane, cid] = LUT_OTHER
        self.etab = np.zeros((max(len(tpdos), 1), E_COLS), dtype=np.int64)
        slots = 0
        for e, (lane, cob_id, drive, size, objects, fb_entry, slot) in enumerate(tpdos):
            self.lut[lane, cob_id] = e
            row = self.etab[e]
            row[E_DRIVE], row[E_FEEDBACK], row[E_SLOT], row[E_SIZE], row[E_NOBJ] = (
                drive, int(fb_entry), slot, size, len(objects))
            for q, (obj, off) in enumerate(objects):
                row[E_OBJ + 2 * q], row[E_OBJ + 2 * q + 1] = TPDO_KIND[obj], off
            slots = max(slots, slot + 1)
        self.seen = np.full(max(slots, 1), -1, dtype=np.int64)
        self.others = np.zeros(K, dtype=np.int64)
        self.scratch = np.zeros(4, dtype=np.int64)
        # ---- the codec's arrays
        self.fb = feedback
        self.counts = counts
        self.m_per_count, self.ppn, self.maxp = m_per_count, permille_per_n, max_permille
        self.last_cw, self.torque = last_cw, torque
        self.st = st
        self.has_velocity, self.has_inputs = bool(has_velocity), bool(has_inputs)
        self._cw_in = np.zeros(n, dtype=np.uint16)
        self._force_in = np.zeros(n)
        # ---- the context the entry points take (drivers.batchio.CONTEXT_ARRAYS)
        for name in ("statusword", "torque_permille", "digital_inputs", "position_m", "velocity_m_s",
                     "home_switch", "missed", "fresh"):
            setattr(self, name, getattr(feedback, name))
        self.ctx = ctx = np.zeros(C_SIZE, dtype=np.int64)
        ctx[C_N], ctx[C_L], ctx[C_R], ctx[C_E], ctx[C_S], ctx[C_K] = n, L, R, len(tpdos), len(self.seen), K
        ctx[C_HAS_VELOCITY], ctx[C_HAS_INPUTS] = self.has_velocity, self.has_inputs
        ctx[C_STAMPED], ctx[C_TX_BYTES] = self.stamped, len(self.tx_frames)
        self._keep = []                      # every array the context points into, kept alive here
        for slot, (name, dtype) in CONTEXT_ARRAYS.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or not a.flags.c_contiguous:
                raise TypeError(f"{name}: a C-contiguous {np.dtype(dtype)} array is needed")
            self._keep.append(a)
            ctx[slot] = a.ctypes.data
        assert self.counts.shape == (2, n) and self.rtab.shape == (R, R_COLS) and len(self.tx_hdr) == R + L

    # ------------------------------------------------------------------ helpers
    def _fail(self, what: str) -> BusError:
        e = int(self.st[ST_ERRNO])
        lane = int(self.st[ST_LANE])
        exc = BusError(self.names[lane] if 0 <= lane < self.L else "?",
                       f"{what} failed: [Errno {e}] {os.strerror(e)}")
        exc.__cause__ = OSError(e, os.strerror(e))
        return exc

    def _hand_over(self) -> None:
        """The frames the kernel left for Python (rows in ``others`` of bus st[ST_LANE])."""
        st, rx, on_other = self.st, self.rx, self.on_other
        lane = int(st[ST_LANE])
        hdr = self.rx_hdr32
        for j in range(int(st[ST_NOTHER])):
            k = int(self.others[j])
            n = int(hdr[k * MMSGHDR_WORDS + MSG_LEN_WORD])
            row = rx[k]
            cid = int(row[0]) | int(row[1]) << 8 | int(row[2]) << 16 | int(row[3]) << 24
            length = 0 if n < CAN_MTU else min(int(row[4]), n - DATA_OFFSET)
            on_other(lane, cid, row[DATA_OFFSET:DATA_OFFSET + length].tobytes())
        st[ST_NOTHER] = 0

    # ------------------------------------------------------------------ the cycle
    def send_sync(self) -> None:
        """:raises BusError: a bus refused the SYNC (naming the bus and the errno)."""
        fds = self._tx_fds
        for lane, sock in enumerate(self._tx):
            fds[lane] = sock.fileno()
        if self._sync_k(self.ctx):
            raise self._fail("send 0x080 (SYNC)")

    def _commands_args(self, controlword, force_n):
        cw = controlword
        if type(cw) is not np.ndarray or cw.dtype != np.uint16 or cw.ndim != 1:
            cw = self._cw_in
            cw[:] = controlword
        f = force_n
        if type(f) is not np.ndarray or f.dtype != np.float64 or f.ndim != 1:
            f = self._force_in
            f[:] = force_n
        return cw, f

    def _commands_failed(self) -> BusError:
        at = int(self.tx_iov["iov_base"][int(self.st[ST_INDEX])]) - self.tx_frames.ctypes.data
        cid = int.from_bytes(self.tx_frames[at:at + 4].tobytes(), "little")
        return self._fail(f"sendmmsg of the RPDOs from 0x{cid:03X}")

    def send_commands(self, controlword, force_n) -> None:
        """:raises BusError: a bus refused an RPDO (naming the bus, the COB-ID and the errno)."""
        cw, f = self._commands_args(controlword, force_n)
        fds = self._tx_fds
        for lane, sock in enumerate(self._tx):
            fds[lane] = sock.fileno()
        if self._commands_k(self.ctx, cw, f):
            raise self._commands_failed()

    def end_cycle(self, controlword, force_n) -> None:
        """:meth:`send_commands`, :meth:`drain` and :meth:`send_sync` in one compiled call (the
        frames for Python handed over between).

        :raises BusError: as those three (the first that failed)."""
        cw, f = self._commands_args(controlword, force_n)
        for fds, socks in ((self._tx_fds, self._tx), (self._rx_fds, self._rx)):
            for lane, sock in enumerate(socks):
                fds[lane] = sock.fileno()
        r = self._end_cycle_k(self.ctx, cw, f, False)
        while r != DONE:
            if r == OTHERS:
                self._hand_over()
            elif r == FAILED_COMMANDS:
                raise self._commands_failed()
            elif r == FAILED_DRAIN:
                raise self._fail("receive (recvmmsg)")
            elif r == FAILED_SYNC:
                raise self._fail("send 0x080 (SYNC)")
            r = self._end_cycle_k(self.ctx, cw, f, True)

    def collect(self, deadline_s: float, cycle: int, finish: bool) -> None:
        """Read until every TPDO due is in or ``deadline_s``; the feedback finished if ``finish``.

        :raises BusError: a socket failed (naming the bus and the errno).
        """
        fds = self._rx_fds
        for lane, sock in enumerate(self._rx):
            fds[lane] = sock.fileno()
        r = self._collect_k(self.ctx, cycle, deadline_s, finish, False)
        while r != DONE:
            if r == OTHERS:
                self._hand_over()
            elif r == FAILED:
                raise self._fail("receive (recvmmsg)")
            r = self._collect_k(self.ctx, cycle, deadline_s, finish, True)

    def drain(self) -> int:
        """Handle everything queued (TPDOs stale); the number of frames read.

        :raises BusError: a socket failed (naming the bus and the errno).
        """
        fds = self._rx_fds
        for lane, sock in enumerate(self._rx):
            fds[lane] = sock.fileno()
        r = self._drain_k(self.ctx, False)
        while r != DONE:
            if r == OTHERS:
                self._hand_over()
            elif r == FAILED:
                raise self._fail("receive (recvmmsg)")
            r = self._drain_k(self.ctx, True)
        return int(self.st[ST_HANDLED])


__all__ = ["BatchedLanes", "warm_up"]
