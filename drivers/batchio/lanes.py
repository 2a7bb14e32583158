"""The buses of a cyclic codec as the kernels of :mod:`drivers.batchio.kernels` see them: their PDO
tables, the codec's arrays and one context of addresses, allocated once.

- :class:`BatchedLanes`: the raw buses on the batched path, with their sockets' buffers; each
  cycle operation one kernel call, the frames the kernels leave for Python handed over.
- :class:`FrameLanes`: the buses that go frame by frame (python-can ports; raw ports with the
  batched path off): the codec moves the frames, and each frame, SYNC, set of commands and the
  feedback goes through the same kernels (one implementation of decode, counters, force to per
  mille, RPDO bytes and the feedback in SI units for both paths).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

import numpy as np

from drivers.batchio.abi import (
    C_E,
    C_HAS_INPUTS,
    C_HAS_VELOCITY,
    C_K,
    C_L,
    C_N,
    C_R,
    C_S,
    C_SIZE,
    C_STAMPED,
    C_TX_BYTES,
    C_X,
    CONTEXT_ARRAYS,
    DONE,
    E_COLS,
    E_DRIVE,
    E_FEEDBACK,
    E_NOBJ,
    E_OBJ,
    E_PER_OBJ,
    E_SIZE,
    E_SLOT,
    EXTRA_KIND,
    FAILED,
    FAILED_COMMANDS,
    FAILED_DRAIN,
    FAILED_SYNC,
    IOVEC,
    LUT_NONE,
    LUT_OTHER,
    MAX_TPDO_OBJECTS,
    MMSGHDR,
    MMSGHDR_WORDS,
    MSG_LEN_WORD,
    OTHERS,
    R_COLS,
    R_DATA,
    R_DRIVE,
    R_NOBJ,
    R_OBJ,
    RPDO_KIND,
    RX_ROWS,
    SOCKET_SLOTS,
    ST_ERRNO,
    ST_HANDLED,
    ST_INDEX,
    ST_LANE,
    ST_NOTHER,
    TPDO_KIND,
    NoSocket,
    layout_supported,
    warm_up_tables,
)
from drivers.batchio.entry import (
    FRAME_SIGNATURES,
    SIGNATURES,
    arm_kernel,
    collect_kernel,
    commands_kernel,
    drain_kernel,
    end_cycle_kernel,
    finish_kernel,
    frame_kernel,
    pack_kernel,
    sync_kernel,
)
from drivers.canframe import CAN_MTU, CANFD_BRS, CANFD_FDF, CANFD_MTU, DATA_OFFSET, FD_HEADER
from drivers.errors import BusError
from drivers.syscalls import CONTROLLEN, timestamps_on

_warm = {"all": False, "frames": False}


def _compile(signatures: dict) -> None:
    """Each kernel compiled (or loaded from numba's cache) for its one signature, further
    compilation disabled (another argument type raises TypeError instead of compiling in a
    cycle)."""
    for kernel, sig in signatures.items():
        if not kernel.signatures:
            kernel.compile(sig)
            kernel.disable_compile()


def warm_up() -> float:
    """Compile every kernel (:func:`_compile`) and run each once on dummy buses (fd -1: every call
    fails with EBADF, nothing is sent).  Seconds taken; a second call costs nothing."""
    t0 = time.perf_counter()
    if _warm["all"]:
        return 0.0
    _compile(SIGNATURES)
    dummy = BatchedLanes(["warm-up"], [NoSocket()], [NoSocket()], [False], **warm_up_tables(),
                         on_other=lambda *a: None, warm=False, stamped=False)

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
    _warm_frames()
    _warm["all"] = True
    return time.perf_counter() - t0


def warm_up_frames() -> float:
    """Compile the frame path's kernels only (:data:`drivers.batchio.kernels.FRAME_SIGNATURES`:
    none of them makes a system call, so they run where the batched path cannot) and run each
    once.  Seconds taken; a second call costs nothing."""
    t0 = time.perf_counter()
    if _warm["frames"]:
        return 0.0
    _compile(FRAME_SIGNATURES)
    _warm_frames()
    return time.perf_counter() - t0


def _warm_frames() -> None:
    dummy = FrameLanes(["warm-up"], [False], **warm_up_tables(), warm=False)
    dummy.arm(True)
    dummy.pack(np.zeros(1, np.uint16), np.zeros(1))
    dummy.take(0, 0x181, bytes(6), 0, 6, False, 1)
    dummy.finish()
    _warm["frames"] = True


class LaneTables:
    """Some of a codec's buses as the kernels see them: PDO tables, the codec's arrays, the
    context (:data:`drivers.batchio.abi.CONTEXT_ARRAYS`).

    :param names: bus names (for :class:`BusError`); ``fds``: per bus, CAN FD frames.
    :param tpdos: ``(bus, cob_id, drive, size, [(object, offset)], feedback, slot)`` per TPDO; an
        extra object (one the cycle does not consume) as ``(object, offset, struct code, slot in
        extras)``.
    :param rpdos: ``(bus, cob_id, drive, size, [(object, offset)], constant data)`` per RPDO (the
        data with its extras' values, written once); their data in :attr:`tx_frames` from :attr:`rpdo_data`.
    :param others: per bus the COB-IDs that go to Python (heartbeat, EMCY, SDO reply).
    :param lane_init: per bus (TPDOs on every SYNC, TPDOs mapping 0x6064).
    :param feedback: the codec's :class:`drivers.cyclic.Feedback`; ``counts``: (2, n) int64,
        position and velocity counts; ``st``: the status array (codec counters first);
        ``extras``: float64, the extra objects' latest values (at least one element).
    """

    sockets = False      #: the context's socket slots (SOCKET_SLOTS) are filled

    def __init__(self, names: Sequence[str], fds: Sequence[bool], *, n: int, tpdos, rpdos, others,
                 lane_init, feedback, counts: np.ndarray, m_per_count: np.ndarray,
                 permille_per_n: np.ndarray, max_permille: np.ndarray, last_cw: np.ndarray,
                 torque: np.ndarray, st: np.ndarray, has_velocity: bool = False,
                 has_inputs: bool = False, home_bits: np.ndarray | None = None,
                 extras: np.ndarray | None = None):
        self.names = list(names)
        self.L = L = len(names)
        # ---- SYNC
        self.lane_init = np.array(lane_init, dtype=np.int64).reshape(L, 2)
        self.lane_state = np.zeros((L, 2), dtype=np.int64)
        # ---- RPDOs and SYNC: one contiguous buffer, per bus a run of 16- or 72-byte RPDO rows
        # and then its 16-byte SYNC row (sent with them when the cycle ends: end_cycle_kernel)
        order = sorted(range(len(rpdos)), key=lambda j: rpdos[j][0])
        R = len(rpdos)
        self.lane_first = np.zeros(L + 1, dtype=np.int64)        #: a bus's first row (its SYNC: the next bus's - 1)
        rows: list[tuple[int, int, int, int]] = []               # (lane, cob_id, mtu, RPDO or -1)
        for lane in range(L):
            self.lane_first[lane] = len(rows)
            rows += [(lane, rpdos[j][1], CANFD_MTU if fds[lane] else CAN_MTU, j) for j in order
                     if rpdos[j][0] == lane]
            rows.append((lane, 0x080, CAN_MTU, -1))
        self.lane_first[L] = len(rows)
        self.tx_frames = np.zeros(sum(r[2] for r in rows), dtype=np.uint8)
        self.rtab = np.zeros((R, R_COLS), dtype=np.int64)
        #: per row (byte offset in tx_frames, MTU)
        self.row_spans: list[tuple[int, int]] = []
        #: per RPDO as given, the byte offset of its data in tx_frames
        self.rpdo_data = [0] * R
        at = q = 0
        for lane, cob_id, mtu, j in rows:
            if j < 0:
                FD_HEADER.pack_into(self.tx_frames, at, cob_id, 0, 0)
            else:
                _, _, drive, size, objects, const = rpdos[j]
                self.tx_frames[at + DATA_OFFSET:at + mtu][:len(const)] = np.frombuffer(const, np.uint8)
                FD_HEADER.pack_into(self.tx_frames, at, cob_id, size, CANFD_FDF | CANFD_BRS if fds[lane] else 0)
                self.rtab[q, R_DRIVE], self.rtab[q, R_DATA], self.rtab[q, R_NOBJ] = (
                    drive, at + DATA_OFFSET, len(objects))
                for k, (obj, off) in enumerate(objects):
                    self.rtab[q, R_OBJ + 2 * k] = RPDO_KIND[obj]
                    self.rtab[q, R_OBJ + 2 * k + 1] = off
                self.rpdo_data[j] = at + DATA_OFFSET
                q += 1
            self.row_spans.append((at, mtu))
            at += mtu
        # ---- TPDOs: lookup tables, entries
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
            if len(objects) > MAX_TPDO_OBJECTS:
                raise ValueError(f"TPDO 0x{cob_id:03X} maps {len(objects)} objects (at most {MAX_TPDO_OBJECTS})")
            for k, obj in enumerate(objects):
                at = E_OBJ + E_PER_OBJ * k
                if len(obj) == 2:
                    row[at], row[at + 1] = TPDO_KIND[obj[0]], obj[1]
                else:                          # an extra: (object, offset, struct code, slot)
                    row[at], row[at + 1], row[at + 2] = EXTRA_KIND[obj[2]], obj[1], obj[3]
            slots = max(slots, slot + 1)
        self.n_tpdos = len(tpdos)
        self.seen = np.full(max(slots, 1), -1, dtype=np.int64)
        #: one frame handled outside a kernel's own receive loop (take), its data at DATA_OFFSET
        self.frame_row = np.zeros(CANFD_MTU, dtype=np.uint8)
        self._frame_data = memoryview(self.frame_row)[DATA_OFFSET:]
        # ---- the codec's arrays
        self.fb = feedback
        self.counts = counts
        self.m_per_count, self.ppn, self.maxp = m_per_count, permille_per_n, max_permille
        self.last_cw, self.torque = last_cw, torque
        self.st = st
        self.has_velocity, self.has_inputs = bool(has_velocity), bool(has_inputs)
        #: per drive the mask of its home switch's bit of 0x60FD, then the active-low bits
        self.home_bits = (np.ascontiguousarray(home_bits, dtype=np.uint32) if home_bits is not None
                          else np.array([4] * n + [0] * n, dtype=np.uint32))
        self.extras = extras if extras is not None else np.zeros(1)
        self._cw_in = np.zeros(n, dtype=np.uint16)
        self._force_in = np.zeros(n)
        for name in ("statusword", "torque_permille", "digital_inputs", "position_m", "velocity_m_s",
                     "home_switch", "missed", "fresh"):
            setattr(self, name, getattr(feedback, name))
        self.n = n
        self._frame_k = frame_kernel

    def _context(self, rows: int = 0, stamped: bool = False) -> np.ndarray:
        """The context the entry points take: sizes, then the address of every array (those of
        the socket slots only where :attr:`sockets`), each kept alive here."""
        n, R = self.n, len(self.rtab)
        self.ctx = ctx = np.zeros(C_SIZE, dtype=np.int64)
        ctx[C_N], ctx[C_L], ctx[C_R], ctx[C_E], ctx[C_S], ctx[C_K] = (n, self.L, R, self.n_tpdos,
                                                                      len(self.seen), rows)
        ctx[C_HAS_VELOCITY], ctx[C_HAS_INPUTS] = self.has_velocity, self.has_inputs
        ctx[C_STAMPED], ctx[C_TX_BYTES], ctx[C_X] = stamped, len(self.tx_frames), len(self.extras)
        self._keep = []                      # every array the context points into, kept alive here
        for slot, (name, dtype) in CONTEXT_ARRAYS.items():
            if slot in SOCKET_SLOTS and not self.sockets:
                continue
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or not a.flags.c_contiguous:
                raise TypeError(f"{name}: a C-contiguous {np.dtype(dtype)} array is needed")
            self._keep.append(a)
            ctx[slot] = a.ctypes.data
        assert self.counts.shape == (2, n) and self.rtab.shape == (R, R_COLS)
        return ctx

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

    def take(self, lane: int, cid: int, buf, off: int, length: int, stale: bool, cycle: int) -> int:
        """One frame of bus ``lane`` received outside a kernel's receive loop, ``length`` data
        bytes of ``buf`` from ``off``: F_TAKEN (a TPDO, decoded and counted as the kernels do;
        ``stale``: an answer to an earlier SYNC), F_HAND_OVER (for Python; an error frame is
        counted) or F_IGNORED."""
        if length > CANFD_MTU - DATA_OFFSET:
            length = CANFD_MTU - DATA_OFFSET
        self._frame_data[:length] = memoryview(buf)[off:off + length]
        return self._frame_k(self.ctx, lane, cid, length, stale, cycle)


class FrameLanes(LaneTables):
    """The buses of a codec that go frame by frame: the codec sends and receives, these tables
    and the kernels do the rest (:meth:`take` each frame, :meth:`arm` at the SYNC, :meth:`pack`
    the commands, :meth:`finish` the feedback)."""

    def __init__(self, names: Sequence[str], fds: Sequence[bool], *, warm: bool = True, **tables):
        if warm:
            warm_up_frames()
        super().__init__(names, fds, **tables)
        self._context()
        self._arm_k, self._pack_k, self._finish_k = arm_kernel, pack_kernel, finish_kernel

    def arm(self, clear_fresh: bool) -> None:
        """Every bus's TPDO counts armed for a SYNC; ``fresh`` cleared if ``clear_fresh``."""
        self._arm_k(self.ctx, clear_fresh)

    def due(self, lane: int) -> bool:
        """Bus ``lane`` still has TPDOs due on this SYNC."""
        s = self.lane_state
        return s[lane, 0] > 0 or s[lane, 1] > 0

    def pack(self, controlword, force_n) -> None:
        """Controlwords and forces (as per mille, clipped, NaN 0) into :attr:`last_cw`,
        :attr:`torque` and every RPDO's bytes in :attr:`tx_frames` (from :attr:`rpdo_data`)."""
        cw, f = self._commands_args(controlword, force_n)
        self._pack_k(self.ctx, cw, f)

    def finish(self) -> None:
        """The feedback in SI units from the counts; ``missed`` counted."""
        self._finish_k(self.ctx)


class BatchedLanes(LaneTables):
    """The raw buses of a codec, with their preallocated buffers and tables.

    :param tx: ``tx``/``rx``: per bus the sending and the receiving socket (their ``fileno()`` is
        read at every call: a closed socket fails with EBADF, never writes to a reused
        descriptor); the tables as :class:`LaneTables`.
    :param others: those COB-IDs go to ``on_other(bus, can_id, data)``.
    :param stamped: receive timestamps where the sockets give them (False: the cycle's end
        drains before its SYNC, as on a socket without them).
    """

    sockets = True

    def __init__(self, names: Sequence[str], tx: Sequence, rx: Sequence, fds: Sequence[bool], *,
                 on_other: Callable[[int, int, bytes], None], warm: bool = True,
                 stamped: bool = True, **tables):
        problem = layout_supported()
        if problem:
            raise RuntimeError(f"the batched raw path cannot run here: {problem}")
        if warm:
            warm_up()
        super().__init__(names, fds, **tables)
        self._sync_k, self._commands_k = sync_kernel, commands_kernel
        self._collect_k, self._drain_k = collect_kernel, drain_kernel
        self._end_cycle_k = end_cycle_kernel
        L = self.L
        self._tx, self._rx = list(tx), list(rx)
        self._tx_fds = np.full(L, -1, dtype=np.int64)
        self._rx_fds = np.full(L, -1, dtype=np.int64)
        self.on_other = on_other
        # ---- the rows' iovecs and headers
        self.tx_hdr = np.zeros(len(self.row_spans), dtype=MMSGHDR)
        self.tx_iov = np.zeros(len(self.row_spans), dtype=IOVEC)
        base = self.tx_frames.ctypes.data
        for row, (at, mtu) in enumerate(self.row_spans):
            self.tx_iov[row] = (base + at, mtu)
        self.tx_hdr["msg_iov"] = self.tx_iov.ctypes.data + np.arange(len(self.tx_iov), dtype=np.uint64) * 16
        self.tx_hdr["msg_iovlen"] = 1
        self.tx_hdr32 = self.tx_hdr.view(np.uint32)
        self.sync_ns = np.zeros(L, dtype=np.int64)
        # ---- TPDOs: (K, 72) receive rows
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
        self.stamped = stamped and all(timestamps_on(sock) for sock in self._rx)
        self.others = np.zeros(K, dtype=np.int64)
        self.scratch = np.zeros(4, dtype=np.int64)
        self._context(K, self.stamped)
        assert len(self.tx_hdr) == len(self.rtab) + L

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


__all__ = ["BatchedLanes", "FrameLanes", "LaneTables", "warm_up", "warm_up_frames"]
