"""The batched, compiled raw path of the cyclic codec: one ``sendmmsg`` for a bus's RPDOs, one
``recvmmsg`` per read of its TPDOs, and numba kernels that pack and decode every frame.

:class:`BatchedLanes` serves the buses of a :class:`drivers.cyclic.CyclicCodec` that have a raw
socket (:class:`drivers.cyclic.RawFramePort`: python-can's ``socketcan``, ``udp_can``).  Each
cycle operation is one compiled call for all those buses, and that call makes the system calls
itself (libc's ``send``, ``sendmmsg``, ``recvmmsg``, ``ppoll``, ``clock_gettime`` declared as
external symbols, so the compiled code is cacheable; errno from ``__errno_location``):

- :func:`sync_kernel`: clears ``fresh``, arms the per-bus pending/missing counters, ``send`` of
  the one preallocated SYNC frame per bus;
- :func:`commands_kernel`: force -> per mille (``force_n * permille_per_n``, NaN -> 0, clipped to
  0x6072, ``rint``, i16) and controlword + torque packed into the RPDO rows of one contiguous
  buffer (per bus a run of 16-byte ``can_frame`` or 72-byte ``canfd_frame`` rows), then one
  ``sendmmsg`` per bus (msg_name NULL: the udp_can socket is connected, a CAN_RAW socket bound);
- :func:`collect_kernel`: per bus, ``recvmmsg(MSG_DONTWAIT)`` of at most the number of TPDOs
  still due into a (K, 72) buffer, every frame decoded through a table ``can_id`` -> TPDO entry
  (the table is indexed only by a ``can_id`` without flags, so an extended, remote or error frame
  never matches), ``ppoll`` on the socket for the time left until every TPDO due on this SYNC is
  in or the deadline passes; then the feedback in SI units.  Frames that are not TPDOs (heartbeat,
  EMCY, SDO reply) are returned as row indices: Python hands them to ``on_frame`` and calls again;
- :func:`drain_kernel`: everything queued, TPDOs decoded as stale;
- :func:`end_cycle_kernel`: the cycle's end.  The receiving sockets have SO_TIMESTAMPNS on, so
  every frame carries the kernel's receive time (one ``struct timespec`` in each row's control
  buffer): per bus one ``sendmmsg`` of its RPDOs and then its SYNC, its SYNC time noted just
  before, and nothing drained; the next :func:`collect_kernel` decodes a TPDO received before its
  bus's SYNC time as stale, as the drain would have (same feedback and counters, the frames left
  for Python handed over bus by bus: tests/test_batchio.py).  One system call per bus instead of
  three (RPDOs, drain, SYNC), which is what a socket without timestamps still takes.

Every system call on a bus goes through :func:`sendmmsg_fd`, :func:`recvmmsg_fd` and
:func:`wait_readable`, which also take the end of an in-process memory bus (its ``fileno()`` a
handle above any descriptor, :mod:`drivers.memorybus`) and call its rings instead, with the same
arrays and answers; the libc declarations are :mod:`drivers.syscalls`'.

Reading at most ``max(pending, missing)`` frames per ``recvmmsg`` in :func:`collect_kernel` makes
the batched path consume exactly the frames the per-frame path would: a frame clears at most one
pending and one missing TPDO, so the per-frame loop reads at least that many more before it stops.

Everything is allocated once, in :class:`BatchedLanes`; :func:`warm_up` compiles (or loads from
numba's cache) each kernel for its one signature and runs it once, and is called when a
:class:`BatchedLanes` is built (so when the codec is), never in a cycle.

Layouts (Linux, LP64: x86_64 and arm64; :data:`MMSGHDR` is checked against ctypes' layout of the
same structs, :class:`Mmsghdr`, in the tests)::

    struct iovec   { void *iov_base; size_t iov_len; }                                16 bytes
    struct msghdr  { void *msg_name; socklen_t msg_namelen; struct iovec *msg_iov;
                     size_t msg_iovlen; void *msg_control; size_t msg_controllen;
                     int msg_flags; }                                                 56 bytes
    struct mmsghdr { struct msghdr msg_hdr; unsigned int msg_len; }                    64 bytes
    struct pollfd  { int fd; short events; short revents; }                            8 bytes
"""

from __future__ import annotations

import ctypes
import os
import sys
import time
from typing import Callable, Sequence

import numba
import numpy as np
from numba import types as nt

from drivers.canframe import CAN_MTU, CANFD_BRS, CANFD_FDF, CANFD_MTU, DATA_OFFSET, FD_HEADER
from drivers.errors import BusError
from drivers.memorybus import MEMORY_TAG, ring_recvmmsg, ring_sendmmsg, ring_waiting
from drivers.syscalls import (CONTROLLEN, EAGAIN, EINTR, MSG_DONTWAIT, POLLIN, SO_TIMESTAMPNS,
                              SOL_SOCKET, _ptr, c_ppoll, c_recvmmsg, c_sendmmsg, get_errno, monotonic,
                              realtime_ns, sleep_s)

# ---------------------------------------------------------------------- layouts


class Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.c_void_p), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", Msghdr), ("msg_len", ctypes.c_uint)]


#: ``struct iovec``
IOVEC = np.dtype({"names": ["iov_base", "iov_len"], "formats": [np.uint64, np.uint64],
                  "offsets": [0, 8], "itemsize": 16})
#: ``struct mmsghdr``, the ``msghdr`` fields flattened
MMSGHDR = np.dtype({"names": ["msg_name", "msg_namelen", "msg_iov", "msg_iovlen", "msg_control",
                              "msg_controllen", "msg_flags", "msg_len"],
                    "formats": [np.uint64, np.uint32, np.uint64, np.uint64, np.uint64, np.uint64,
                                np.int32, np.uint32],
                    "offsets": [0, 8, 16, 24, 32, 40, 48, 56], "itemsize": 64})
MSG_LEN_WORD = 56 // 4            #: msg_len as a uint32 index within one mmsghdr
MMSGHDR_WORDS = 64 // 4

MSG_CONTROLLEN_WORD = 40 // 4               #: msg_controllen (size_t) as a uint32 index in an mmsghdr

#: frames read by one recvmmsg at most (rows of the receive buffer)
RX_ROWS = 64

# collect_kernel / drain_kernel results
DONE, OTHERS, INTERRUPTED, FAILED = 0, 1, 2, -1
# the status array: codec counters first (CyclicCodec.stale_frames, ...), then call results
ST_STALE, ST_BAD, ST_ERROR, ST_ERRNO, ST_LANE, ST_NOTHER, ST_HANDLED, ST_INDEX = range(8)
ST_SIZE = 8
# TPDO entry table columns: drive, feedback (maps 0x6064), slot (every-SYNC slot or -1), size in
# bytes, number of objects, then per object (kind, data offset)
E_DRIVE, E_FEEDBACK, E_SLOT, E_SIZE, E_NOBJ, E_OBJ = range(6)
E_COLS = E_OBJ + 2 * 5
# object kinds of a TPDO entry
O_STATUSWORD, O_POSITION, O_VELOCITY, O_TORQUE, O_INPUTS = range(5)
TPDO_KIND = {0x6041: O_STATUSWORD, 0x6064: O_POSITION, 0x606C: O_VELOCITY, 0x6077: O_TORQUE,
             0x60FD: O_INPUTS}
# RPDO table columns: drive, byte offset of the frame's data in the frame buffer, number of
# objects, then per object (kind, offset): kind 0 controlword (u16), 1 target torque (i16)
R_DRIVE, R_DATA, R_NOBJ, R_OBJ = range(4)
R_COLS = R_OBJ + 2 * 2
RPDO_KIND = {0x6040: 0, 0x6071: 1}
# lookup table values besides an entry index
LUT_NONE, LUT_OTHER = -1, -2


def layout_supported() -> str | None:
    """Why the batched path cannot run here (None when it can): Linux, LP64, little-endian, the
    struct layouts above, and libc's ``sendmmsg``/``recvmmsg``."""
    if not sys.platform.startswith("linux"):
        return f"sendmmsg/recvmmsg are Linux calls (this is {sys.platform})"
    if sys.byteorder != "little" or ctypes.sizeof(ctypes.c_void_p) != 8:
        return "the layouts here are those of a little-endian LP64 Linux"
    if (ctypes.sizeof(Iovec), ctypes.sizeof(Msghdr), ctypes.sizeof(Mmsghdr)) != (16, 56, 64):
        return "unexpected struct iovec/msghdr/mmsghdr sizes"
    libc = ctypes.CDLL(None, use_errno=True)
    for name in ("sendmmsg", "recvmmsg", "ppoll", "__errno_location"):
        if not hasattr(libc, name):
            return f"libc has no {name}"
    return None


# ---------------------------------------------------------------------- kernels
# Module level (numba caches module-level functions only); this module is imported by the codec
# only when a bus has a raw port, so the virtual path never imports numba.


_jit = numba.njit(cache=True)


@_jit
def sendmmsg_fd(fd, hdr_address, n):
    """``sendmmsg`` (MSG_DONTWAIT) of ``n`` mmsghdrs on ``fd``, a socket or a memory bus's end
    (:mod:`drivers.memorybus`): the number sent, or -errno."""
    if fd >= MEMORY_TAG:
        return np.int64(ring_sendmmsg(fd, hdr_address, n))
    r = c_sendmmsg(fd, _ptr(hdr_address), n, MSG_DONTWAIT)
    if r < 0:
        return -np.int64(get_errno())
    return np.int64(r)


@_jit
def recvmmsg_fd(fd, hdr_address, n):
    """``recvmmsg`` (MSG_DONTWAIT) of at most ``n`` frames on ``fd``, a socket or a memory bus's
    end: the number received, or -errno."""
    if fd >= MEMORY_TAG:
        return np.int64(ring_recvmmsg(fd, hdr_address, n))
    r = c_recvmmsg(fd, _ptr(hdr_address), n, MSG_DONTWAIT, _ptr(0))
    if r < 0:
        return -np.int64(get_errno())
    return np.int64(r)


@_jit
def reset_control(hdr, n):
    """Room for one timestamp in the control buffer of receive rows 0..n-1 (recvmmsg writes
    back the length it used)."""
    for k in range(n):
        hdr[k * MMSGHDR_WORDS + MSG_CONTROLLEN_WORD] = CONTROLLEN
        hdr[k * MMSGHDR_WORDS + MSG_CONTROLLEN_WORD + 1] = 0


@_jit
def received_ns(hdr, ctl, k):
    """The kernel's receive time of row ``k`` in ns (SCM_TIMESTAMPNS), or -1 when it has none."""
    if hdr[k * MMSGHDR_WORDS + MSG_CONTROLLEN_WORD] < CONTROLLEN:
        return np.int64(-1)
    c = ctl[k]
    if c[0] < CONTROLLEN or c[1] != (SOL_SOCKET | (SO_TIMESTAMPNS << 32)):
        return np.int64(-1)
    return c[2] * 1000000000 + c[3]


@_jit
def wait_readable(fd, seconds, scratch):
    """ppoll ``fd`` for POLLIN at most ``seconds``: 1 readable, 0 timed out, -errno.  A memory
    bus's end is readable when a frame waits; else nothing can come in this thread, so the wait
    is slept out (:mod:`drivers.memorybus`)."""
    if fd >= MEMORY_TAG:
        r = ring_waiting(fd)
        if r != 0:
            return 1 if r > 0 else np.int64(r)
        w = sleep_s(seconds, scratch)
        return 0 if w == 0 else np.int64(w)
    sec = np.int64(seconds)
    scratch[0] = sec
    scratch[1] = np.int64((seconds - sec) * 1e9)
    scratch[2] = (fd & 0xFFFFFFFF) | (POLLIN << 32)        # struct pollfd, little-endian
    r = c_ppoll(_ptr(scratch.ctypes.data + 16), 1, _ptr(scratch.ctypes.data), _ptr(0))
    if r < 0:
        return -get_errno()
    return 1 if r > 0 else 0


@_jit
def torque_permille(force, ppn, maxp):
    t = force * ppn
    if t != t:                              # NaN -> 0; +-Inf are clipped below
        t = 0.0
    if t < -maxp:
        t = -maxp
    if t > maxp:
        t = maxp
    return np.rint(t)


@_jit
def put16(buf, at, v):
    buf[at] = v & 0xFF
    buf[at + 1] = (v >> 8) & 0xFF


@_jit
def send_all(fd, hdr_address, first, count, st):
    """sendmmsg of ``count`` mmsghdrs from index ``first``: 0, or -1 with st[ST_ERRNO] and
    st[ST_INDEX] (the first frame not sent)."""
    sent = 0
    while sent < count:
        r = sendmmsg_fd(fd, hdr_address + (first + sent) * 64, count - sent)
        if r < 0:
            e = -r
            if e == EINTR:
                continue
            st[ST_ERRNO] = e
            st[ST_INDEX] = first + sent
            return -1
        sent += r
    return 0


@_jit
def decode(row, length, entry, etab, statusword, counts, torque, inputs):
    """Decode one TPDO of ``length`` data bytes into the targets; False when it is too short."""
    if length < etab[entry, E_SIZE]:
        return False
    i = etab[entry, E_DRIVE]
    for j in range(etab[entry, E_NOBJ]):
        kind = etab[entry, E_OBJ + 2 * j]
        at = DATA_OFFSET + etab[entry, E_OBJ + 2 * j + 1]
        if kind == O_STATUSWORD:
            statusword[i] = np.uint16(np.int64(row[at]) | (np.int64(row[at + 1]) << 8))
        elif kind == O_TORQUE:
            v = np.int64(row[at]) | (np.int64(row[at + 1]) << 8)
            torque[i] = np.int16(v - 65536 if v >= 32768 else v)
        else:
            v = (np.int64(row[at]) | (np.int64(row[at + 1]) << 8) | (np.int64(row[at + 2]) << 16)
                 | (np.int64(row[at + 3]) << 24))
            if kind == O_INPUTS:
                inputs[i] = np.uint32(v)
            else:
                if v >= 2147483648:
                    v -= 4294967296
                counts[kind - O_POSITION, i] = v
    return True


@_jit
def frame_fields(rx, hdr, k):
    """(can_id, data length) of received row ``k`` (the length clipped to what arrived)."""
    n = np.int64(hdr[k * MMSGHDR_WORDS + MSG_LEN_WORD])
    row = rx[k]
    cid = (np.int64(row[0]) | (np.int64(row[1]) << 8) | (np.int64(row[2]) << 16)
           | (np.int64(row[3]) << 24))
    length = np.int64(row[4])
    if n < CAN_MTU:                         # never from the kernel: a short datagram carries nothing
        length = 0
    elif length > n - DATA_OFFSET:
        length = n - DATA_OFFSET
    return cid, length


@_jit
def arm_sync(lane, fresh, lane_state, lane_init, sync_ns, scratch):
    """Bus ``lane``'s SYNC about to go: its pending/missing TPDO counts armed, its SYNC time noted
    (``sync_ns``: a frame the kernel received before it is stale); the first bus clears ``fresh``."""
    if lane == 0:
        fresh[:] = False
    lane_state[lane, 0] = lane_init[lane, 0]
    lane_state[lane, 1] = lane_init[lane, 1]
    sync_ns[lane] = realtime_ns(scratch)


@_jit
def sync_frames(fds, hdr, lane_first, fresh, lane_state, lane_init, sync_ns, scratch, st):
    """SYNC on every bus (:func:`arm_sync` first): the bus's SYNC row, the last of its rows.
    0, or -1 (st: errno, bus)."""
    address = hdr.ctypes.data
    for lane in range(fds.shape[0]):
        arm_sync(lane, fresh, lane_state, lane_init, sync_ns, scratch)
        if send_all(fds[lane], address, lane_first[lane + 1] - 1, 1, st) < 0:
            st[ST_LANE] = lane
            return -1
    return 0


@_jit
def pack_commands(frames, rtab, controlword, force, ppn, maxp, last_cw, torque):
    """Force -> per mille (clipped, rint) and controlword into every RPDO row."""
    for i in range(ppn.shape[0]):
        torque[i] = np.int64(torque_permille(force[i], ppn[i], maxp[i]))
        last_cw[i] = controlword[i]
    for r in range(rtab.shape[0]):
        i = rtab[r, R_DRIVE]
        at = rtab[r, R_DATA]
        for j in range(rtab[r, R_NOBJ]):
            v = last_cw[i] if rtab[r, R_OBJ + 2 * j] == 0 else torque[i]
            put16(frames, at + rtab[r, R_OBJ + 2 * j + 1], v)


@_jit
def commands_frames(fds, hdr, lane_first, frames, rtab, controlword, force, ppn, maxp,
                    last_cw, torque, st):
    """RPDOs of every drive packed and sent, one sendmmsg per bus (its rows but the last, its
    SYNC).  0, or -1 (st: errno, bus, first row not sent)."""
    pack_commands(frames, rtab, controlword, force, ppn, maxp, last_cw, torque)
    address = hdr.ctypes.data
    for lane in range(fds.shape[0]):
        count = lane_first[lane + 1] - 1 - lane_first[lane]
        if count > 0 and send_all(fds[lane], address, lane_first[lane], count, st) < 0:
            st[ST_LANE] = lane
            return -1
    return 0


@_jit
def commands_sync_frames(fds, hdr, lane_first, frames, rtab, controlword, force, ppn,
                         maxp, last_cw, torque, fresh, lane_state, lane_init, sync_ns, scratch, st):
    """The end of a cycle with receive timestamps: the RPDOs packed, then per bus
    :func:`arm_sync` and one sendmmsg of its RPDOs and its SYNC.  Nothing is drained: a TPDO the
    kernel received before its bus's SYNC time is stale when the next :func:`collect_frames`
    reads it.  0, or -1 (st: errno, bus, first row not sent: the bus's SYNC row is its last,
    ``lane_first[bus + 1] - 1``)."""
    pack_commands(frames, rtab, controlword, force, ppn, maxp, last_cw, torque)
    address = hdr.ctypes.data
    for lane in range(fds.shape[0]):
        arm_sync(lane, fresh, lane_state, lane_init, sync_ns, scratch)
        if send_all(fds[lane], address, lane_first[lane], lane_first[lane + 1] - lane_first[lane], st) < 0:
            st[ST_LANE] = lane
            return -1
    return 0


@_jit
def finish_feedback(counts, m_per_count, position_m, velocity_m_s, has_velocity, inputs,
                    home_switch, has_inputs, fresh, missed):
    for i in range(m_per_count.shape[0]):
        position_m[i] = counts[0, i] * m_per_count[i]
        if has_velocity:
            velocity_m_s[i] = counts[1, i] * m_per_count[i]
        if has_inputs:
            home_switch[i] = (inputs[i] & np.uint32(4)) != 0
        missed[i] = 0 if fresh[i] else missed[i] + 1


@_jit
def collect_frames(fds, hdr, rx, lut, etab, seen, lane_state, cycle, deadline, st, others,
                   statusword, counts, torque, inputs, fresh, scratch, finish, m_per_count,
                   position_m, velocity_m_s, has_velocity, home_switch, has_inputs, missed,
                   stamped, ctl, sync_ns):
    """Read the buses from bus st[ST_LANE] on until every TPDO due is in or ``deadline``.

    ``stamped``: the rows carry the kernel's receive time (``ctl``), and a TPDO received before
    its bus's last SYNC (``sync_ns``) is stale, decoded and counted as :func:`drain_frames` does
    (the cycle's end drains nothing then: :func:`commands_sync_frames`).

    DONE (st[ST_LANE] = number of buses; the feedback finished when ``finish``), OTHERS
    (st[ST_NOTHER] rows in ``others`` of bus st[ST_LANE] for Python: call again), INTERRUPTED
    (a signal: call again) or FAILED (st[ST_ERRNO], bus st[ST_LANE]).
    """
    address = hdr.ctypes.data
    rows = rx.shape[0]
    for lane in range(st[ST_LANE], fds.shape[0]):
        st[ST_LANE] = lane
        fd = fds[lane]
        while lane_state[lane, 0] > 0 or lane_state[lane, 1] > 0:
            want = min(max(lane_state[lane, 0], lane_state[lane, 1]), rows)
            if stamped:
                reset_control(hdr, want)
            r = recvmmsg_fd(fd, address, want)
            if r < 0:
                e = -r
                if e == EINTR:
                    return INTERRUPTED
                if e != EAGAIN:
                    st[ST_ERRNO] = e
                    return FAILED
                remaining = deadline - monotonic(scratch)
                if remaining <= 0.0:
                    break
                w = wait_readable(fd, remaining, scratch)
                if w == 0:
                    break
                if w == -EINTR:
                    return INTERRUPTED
                if w < 0:
                    st[ST_ERRNO] = -w
                    return FAILED
                continue
            nother = 0
            for k in range(r):
                cid, length = frame_fields(rx, hdr, k)
                if cid < 0x800:
                    entry = lut[lane, cid]
                    if entry >= 0:
                        if not decode(rx[k], length, entry, etab, statusword, counts, torque,
                                      inputs):
                            st[ST_BAD] += 1
                            continue
                        if stamped:
                            t = received_ns(hdr, ctl, k)
                            if 0 <= t < sync_ns[lane]:      # an answer to an earlier SYNC
                                if etab[entry, E_FEEDBACK]:
                                    st[ST_STALE] += 1
                                continue
                        slot = etab[entry, E_SLOT]
                        if slot >= 0 and seen[slot] != cycle:
                            seen[slot] = cycle
                            lane_state[lane, 0] -= 1
                        i = etab[entry, E_DRIVE]
                        if etab[entry, E_FEEDBACK] and not fresh[i]:
                            fresh[i] = True
                            lane_state[lane, 1] -= 1
                    elif entry == LUT_OTHER:
                        others[nother] = k
                        nother += 1
                elif cid & 0x20000000:          # an error frame: counted, decoded in Python
                    st[ST_ERROR] += 1
                    others[nother] = k
                    nother += 1
            if nother > 0:
                st[ST_NOTHER] = nother
                return OTHERS
    st[ST_LANE] = fds.shape[0]
    if finish:
        finish_feedback(counts, m_per_count, position_m, velocity_m_s, has_velocity, inputs,
                        home_switch, has_inputs, fresh, missed)
    return DONE


@_jit
def drain_frames(fds, hdr, rx, lut, etab, st, others, statusword, counts, torque, inputs):
    """Everything queued on the buses from bus st[ST_LANE] on, TPDOs decoded as stale;
    st[ST_HANDLED] counts the frames read.  DONE, OTHERS, INTERRUPTED or FAILED as
    :func:`collect_frames`."""
    address = hdr.ctypes.data
    rows = rx.shape[0]
    for lane in range(st[ST_LANE], fds.shape[0]):
        st[ST_LANE] = lane
        while True:
            r = recvmmsg_fd(fds[lane], address, rows)
            if r < 0:
                e = -r
                if e == EAGAIN:
                    break
                if e == EINTR:
                    return INTERRUPTED
                st[ST_ERRNO] = e
                return FAILED
            st[ST_HANDLED] += r
            nother = 0
            for k in range(r):
                cid, length = frame_fields(rx, hdr, k)
                if cid < 0x800:
                    entry = lut[lane, cid]
                    if entry >= 0:
                        if not decode(rx[k], length, entry, etab, statusword, counts, torque,
                                      inputs):
                            st[ST_BAD] += 1
                        elif etab[entry, E_FEEDBACK]:
                            st[ST_STALE] += 1
                    elif entry == LUT_OTHER:
                        others[nother] = k
                        nother += 1
                elif cid & 0x20000000:          # an error frame: counted, decoded in Python
                    st[ST_ERROR] += 1
                    others[nother] = k
                    nother += 1
            if nother > 0:
                st[ST_NOTHER] = nother
                return OTHERS
            if r < rows:
                break
    st[ST_LANE] = fds.shape[0]
    return DONE


# ---- the entry points: one context array (sizes, then the addresses of every array) instead of
# some 25 array arguments, since numba's dispatcher takes about 50 ns to check each one.
C_N, C_L, C_R, C_E, C_S, C_K, C_HAS_VELOCITY, C_HAS_INPUTS, C_STAMPED, C_TX_BYTES = range(10)
(A_TX_FDS, A_RX_FDS, A_FRESH, A_LANE_STATE, A_LANE_INIT, A_ST, A_TX_HDR, A_LANE_FIRST,
 A_TX_FRAMES, A_RTAB, A_PPN, A_MAXP, A_LAST_CW, A_TORQUE, A_RX_HDR, A_RX, A_LUT, A_ETAB, A_SEEN,
 A_OTHERS, A_STATUSWORD, A_COUNTS, A_TORQUE_FB, A_INPUTS, A_SCRATCH, A_M_PER_COUNT, A_POSITION_M,
 A_VELOCITY_M_S, A_HOME_SWITCH, A_MISSED, A_RX_CTL, A_SYNC_NS) = range(10, 10 + 32)
C_SIZE = 10 + 32
#: the context's arrays: (slot, attribute of BatchedLanes, dtype, C-contiguous shape check)
CONTEXT_ARRAYS = {
    A_TX_FDS: ("_tx_fds", np.int64), A_RX_FDS: ("_rx_fds", np.int64),
    A_FRESH: ("fresh", np.bool_), A_LANE_STATE: ("lane_state", np.int64),
    A_LANE_INIT: ("lane_init", np.int64), A_ST: ("st", np.int64), A_TX_HDR: ("tx_hdr32", np.uint32),
    A_LANE_FIRST: ("lane_first", np.int64), A_TX_FRAMES: ("tx_frames", np.uint8),
    A_RTAB: ("rtab", np.int64), A_PPN: ("ppn", np.float64), A_MAXP: ("maxp", np.float64),
    A_LAST_CW: ("last_cw", np.int64), A_TORQUE: ("torque", np.int64), A_RX_HDR: ("rx_hdr32", np.uint32),
    A_RX: ("rx", np.uint8), A_LUT: ("lut", np.int64), A_ETAB: ("etab", np.int64),
    A_SEEN: ("seen", np.int64), A_OTHERS: ("others", np.int64), A_STATUSWORD: ("statusword", np.uint16),
    A_COUNTS: ("counts", np.int64), A_TORQUE_FB: ("torque_permille", np.int16),
    A_INPUTS: ("digital_inputs", np.uint32), A_SCRATCH: ("scratch", np.int64),
    A_M_PER_COUNT: ("m_per_count", np.float64), A_POSITION_M: ("position_m", np.float64),
    A_VELOCITY_M_S: ("velocity_m_s", np.float64), A_HOME_SWITCH: ("home_switch", np.bool_),
    A_MISSED: ("missed", np.int64), A_RX_CTL: ("rx_ctl", np.int64),
    A_SYNC_NS: ("sync_ns", np.int64),
}


@_jit
def _i64(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.int64)


@_jit
def _i64x2(ctx, a, n, m):
    return numba.carray(_ptr(ctx[a]), (n, m), np.int64)


@_jit
def _f64(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.float64)


@_jit
def _bool(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.bool_)


@_jit
def _u8(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.uint8)


@_jit
def _u16(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.uint16)


@_jit
def _u32(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.uint32)


@_jit
def _i16(ctx, a, n):
    return numba.carray(_ptr(ctx[a]), (n,), np.int16)


@_jit
def sync_kernel(ctx):
    """:func:`sync_frames` on the context's arrays."""
    L = ctx[C_L]
    return sync_frames(_i64(ctx, A_TX_FDS, L), _u32(ctx, A_TX_HDR, (ctx[C_R] + L) * MMSGHDR_WORDS),
                       _i64(ctx, A_LANE_FIRST, L + 1), _bool(ctx, A_FRESH, ctx[C_N]),
                       _i64x2(ctx, A_LANE_STATE, L, 2), _i64x2(ctx, A_LANE_INIT, L, 2),
                       _i64(ctx, A_SYNC_NS, L), _i64(ctx, A_SCRATCH, 4), _i64(ctx, A_ST, ST_SIZE))


@_jit
def commands_kernel(ctx, controlword, force):
    """:func:`commands_frames` on the context's arrays."""
    L, R, N = ctx[C_L], ctx[C_R], ctx[C_N]
    return commands_frames(_i64(ctx, A_TX_FDS, L), _u32(ctx, A_TX_HDR, (R + L) * MMSGHDR_WORDS),
                           _i64(ctx, A_LANE_FIRST, L + 1), _u8(ctx, A_TX_FRAMES, ctx[C_TX_BYTES]),
                           _i64x2(ctx, A_RTAB, R, R_COLS), controlword, force, _f64(ctx, A_PPN, N),
                           _f64(ctx, A_MAXP, N), _i64(ctx, A_LAST_CW, N), _i64(ctx, A_TORQUE, N),
                           _i64(ctx, A_ST, ST_SIZE))


@_jit
def commands_sync_kernel(ctx, controlword, force):
    """:func:`commands_sync_frames` on the context's arrays."""
    L, R, N = ctx[C_L], ctx[C_R], ctx[C_N]
    return commands_sync_frames(
        _i64(ctx, A_TX_FDS, L), _u32(ctx, A_TX_HDR, (R + L) * MMSGHDR_WORDS), _i64(ctx, A_LANE_FIRST, L + 1),
        _u8(ctx, A_TX_FRAMES, ctx[C_TX_BYTES]), _i64x2(ctx, A_RTAB, R, R_COLS),
        controlword, force, _f64(ctx, A_PPN, N), _f64(ctx, A_MAXP, N), _i64(ctx, A_LAST_CW, N),
        _i64(ctx, A_TORQUE, N), _bool(ctx, A_FRESH, N), _i64x2(ctx, A_LANE_STATE, L, 2),
        _i64x2(ctx, A_LANE_INIT, L, 2), _i64(ctx, A_SYNC_NS, L), _i64(ctx, A_SCRATCH, 4),
        _i64(ctx, A_ST, ST_SIZE))


@numba.njit(cache=True, nogil=True)
def collect_kernel(ctx, cycle, deadline, finish, resume):
    """:func:`collect_frames` on the context's arrays, from the first bus unless ``resume``.
    Without the GIL: it may wait in ppoll, where other threads must run (as in ``select``)."""
    L, N, K, E = ctx[C_L], ctx[C_N], ctx[C_K], ctx[C_E]
    st = _i64(ctx, A_ST, ST_SIZE)
    if not resume:
        st[ST_LANE] = 0
    return collect_frames(
        _i64(ctx, A_RX_FDS, L), _u32(ctx, A_RX_HDR, K * MMSGHDR_WORDS),
        numba.carray(_ptr(ctx[A_RX]), (K, CANFD_MTU), np.uint8), _i64x2(ctx, A_LUT, L, 0x800),
        _i64x2(ctx, A_ETAB, E, E_COLS), _i64(ctx, A_SEEN, ctx[C_S]), _i64x2(ctx, A_LANE_STATE, L, 2),
        cycle, deadline, _i64(ctx, A_ST, ST_SIZE), _i64(ctx, A_OTHERS, K), _u16(ctx, A_STATUSWORD, N),
        _i64x2(ctx, A_COUNTS, 2, N), _i16(ctx, A_TORQUE_FB, N), _u32(ctx, A_INPUTS, N),
        _bool(ctx, A_FRESH, N), _i64(ctx, A_SCRATCH, 4), finish, _f64(ctx, A_M_PER_COUNT, N),
        _f64(ctx, A_POSITION_M, N), _f64(ctx, A_VELOCITY_M_S, N), ctx[C_HAS_VELOCITY] != 0,
        _bool(ctx, A_HOME_SWITCH, N), ctx[C_HAS_INPUTS] != 0, _i64(ctx, A_MISSED, N),
        ctx[C_STAMPED] != 0, _i64x2(ctx, A_RX_CTL, K, CONTROLLEN // 8), _i64(ctx, A_SYNC_NS, L))


@_jit
def drain_kernel(ctx, resume):
    """:func:`drain_frames` on the context's arrays, from the first bus unless ``resume``."""
    L, N, K, E = ctx[C_L], ctx[C_N], ctx[C_K], ctx[C_E]
    st = _i64(ctx, A_ST, ST_SIZE)
    if not resume:
        st[ST_LANE] = 0
        st[ST_HANDLED] = 0
    return drain_frames(
        _i64(ctx, A_RX_FDS, L), _u32(ctx, A_RX_HDR, K * MMSGHDR_WORDS),
        numba.carray(_ptr(ctx[A_RX]), (K, CANFD_MTU), np.uint8), _i64x2(ctx, A_LUT, L, 0x800),
        _i64x2(ctx, A_ETAB, E, E_COLS), _i64(ctx, A_ST, ST_SIZE), _i64(ctx, A_OTHERS, K),
        _u16(ctx, A_STATUSWORD, N), _i64x2(ctx, A_COUNTS, 2, N), _i16(ctx, A_TORQUE_FB, N),
        _u32(ctx, A_INPUTS, N))


#: end_cycle_kernel's failures: which of its three steps failed (st: errno, bus)
FAILED_COMMANDS, FAILED_DRAIN, FAILED_SYNC = -1, -2, -3


@_jit
def end_cycle_kernel(ctx, controlword, force, resume):
    """The end of a cycle in one call.  With receive timestamps (``C_STAMPED``):
    :func:`commands_sync_frames`, one sendmmsg per bus of its RPDOs and its SYNC, nothing drained
    (DONE, FAILED_COMMANDS or FAILED_SYNC: st[ST_INDEX] is the first row not sent, a bus's SYNC
    row after its RPDOs).  Without: :func:`commands_kernel` (the RPDOs), :func:`drain_kernel`
    (every frame still queued, TPDOs stale) and :func:`sync_kernel` (the SYNC), in that order:
    DONE; OTHERS (frames for Python: call again with ``resume``, which goes on with the drain,
    then the SYNC); INTERRUPTED (call again with ``resume``); FAILED_COMMANDS, FAILED_DRAIN or
    FAILED_SYNC (st: errno, bus)."""
    if ctx[C_STAMPED] != 0:
        if commands_sync_kernel(ctx, controlword, force) == 0:
            return DONE
        st = _i64(ctx, A_ST, ST_SIZE)
        lane = st[ST_LANE]
        sync_row = _i64(ctx, A_LANE_FIRST, ctx[C_L] + 1)[lane + 1] - 1
        return FAILED_SYNC if st[ST_INDEX] == sync_row else FAILED_COMMANDS
    if not resume:
        if commands_kernel(ctx, controlword, force):
            return FAILED_COMMANDS
    r = drain_kernel(ctx, resume)
    if r == FAILED:
        return FAILED_DRAIN
    if r != DONE:
        return r
    if sync_kernel(ctx):
        return FAILED_SYNC
    return DONE


_CTX = nt.Array(nt.int64, 1, "C", readonly=True)
_IN_U16 = nt.Array(nt.uint16, 1, "A", readonly=True)
_IN_F64 = nt.Array(nt.float64, 1, "A", readonly=True)
#: the one signature each entry point is compiled for (warm_up)
SIGNATURES = {
    sync_kernel: (_CTX,),
    commands_kernel: (_CTX, _IN_U16, _IN_F64),
    collect_kernel: (_CTX, nt.int64, nt.float64, nt.boolean, nt.boolean),
    drain_kernel: (_CTX, nt.boolean),
    end_cycle_kernel: (_CTX, _IN_U16, _IN_F64, nt.boolean),
}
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


__all__ = ["BatchedLanes", "warm_up", "layout_supported", "sendmmsg_fd", "recvmmsg_fd", "Iovec", "Msghdr", "Mmsghdr", "IOVEC",
           "MMSGHDR", "RX_ROWS"]
