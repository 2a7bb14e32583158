"""The cyclic codec's numba kernels: the system calls on a bus (a socket or a memory bus's end)
and the PDO codec (decode, counters, force to per mille, RPDO bytes, the feedback in SI units),
for the batched path and the frame path alike; :mod:`drivers.batchio.entry` runs them on a
context array.  Module level (numba caches module-level functions only, by their source file).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from drivers.batchio.abi import (
    DONE,
    E_DRIVE,
    E_FEEDBACK,
    E_NOBJ,
    E_OBJ,
    E_PER_OBJ,
    E_SIZE,
    E_SLOT,
    F_HAND_OVER,
    F_IGNORED,
    F_TAKEN,
    FAILED,
    INTERRUPTED,
    LUT_OTHER,
    MMSGHDR_WORDS,
    MSG_CONTROLLEN_WORD,
    MSG_LEN_WORD,
    O_F32,
    O_I8,
    O_I16,
    O_I32,
    O_INPUTS,
    O_POSITION,
    O_STATUSWORD,
    O_TORQUE,
    O_U8,
    O_U16,
    OTHERS,
    R_DATA,
    R_DRIVE,
    R_NOBJ,
    R_OBJ,
    ST_BAD,
    ST_ERRNO,
    ST_ERROR,
    ST_HANDLED,
    ST_INDEX,
    ST_LANE,
    ST_NOTHER,
    ST_STALE,
)
from drivers.canframe import CAN_MTU, DATA_OFFSET
from drivers.memorybus import MEMORY_TAG, ring_recvmmsg, ring_sendmmsg, ring_waiting
from drivers.syscalls import (
    CONTROLLEN,
    EAGAIN,
    EINTR,
    MSG_DONTWAIT,
    POLLIN,
    SO_TIMESTAMPNS,
    SOL_SOCKET,
    _ptr,
    c_ppoll,
    c_recvmmsg,
    c_sendmmsg,
    get_errno,
    monotonic,
    realtime_ns,
    sleep_s,
)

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
def real32(bits):
    """The IEEE 754 single whose bits are ``bits`` (0..2^32-1), as a float64 (exact; a NaN's
    payload is not kept): the bytes of a REAL32 object without a reinterpreting copy."""
    sign = -1.0 if bits >> 31 else 1.0
    e = (bits >> 23) & 0xFF
    m = bits & 0x7FFFFF
    if e == 255:
        return sign * np.inf if m == 0 else np.nan
    if e == 0:
        return sign * math.ldexp(float(m), -149)
    return sign * math.ldexp(float(m | 0x800000), e - 150)


@_jit
def extra_value(row, at, kind):
    """The extra object of ``kind`` (O_I8 ... O_F32) at ``row[at:]``, little-endian, as float64."""
    v = np.int64(row[at])
    if kind == O_I8:
        return float(v - 256 if v >= 128 else v)
    if kind == O_U8:
        return float(v)
    v |= np.int64(row[at + 1]) << 8
    if kind == O_I16:
        return float(v - 65536 if v >= 32768 else v)
    if kind == O_U16:
        return float(v)
    v |= (np.int64(row[at + 2]) << 16) | (np.int64(row[at + 3]) << 24)
    if kind == O_I32:
        return float(v - 4294967296 if v >= 2147483648 else v)
    if kind == O_F32:
        return real32(v)
    return float(v)


@_jit
def decode(row, length, entry, etab, statusword, counts, torque, inputs, extras):
    """Decode one TPDO of ``length`` data bytes into the targets (an extra object into its slot
    of ``extras``); False when it is too short."""
    if length < etab[entry, E_SIZE]:
        return False
    i = etab[entry, E_DRIVE]
    for j in range(etab[entry, E_NOBJ]):
        kind = etab[entry, E_OBJ + E_PER_OBJ * j]
        at = DATA_OFFSET + etab[entry, E_OBJ + E_PER_OBJ * j + 1]
        if kind == O_STATUSWORD:
            statusword[i] = np.uint16(np.int64(row[at]) | (np.int64(row[at + 1]) << 8))
        elif kind == O_TORQUE:
            v = np.int64(row[at]) | (np.int64(row[at + 1]) << 8)
            torque[i] = np.int16(v - 65536 if v >= 32768 else v)
        elif kind > O_INPUTS:
            extras[etab[entry, E_OBJ + E_PER_OBJ * j + 2]] = extra_value(row, at, kind)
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
def take_tpdo(row, length, entry, stale, lane, cycle, etab, seen, lane_state, fresh, st,
              statusword, counts, torque, inputs, extras):
    """TPDO ``entry`` of bus ``lane`` (``row``: a SocketCAN row, ``length`` data bytes): decoded
    into the targets, then counted: too short is bad (nothing decoded); ``stale`` (an answer to an
    earlier SYNC) counts a stale feedback TPDO; else it clears its every-SYNC slot once per
    ``cycle`` (the bus's pending count) and its drive's feedback once (``fresh``, the bus's missing
    count)."""
    if not decode(row, length, entry, etab, statusword, counts, torque, inputs, extras):
        st[ST_BAD] += 1
        return
    if stale:
        if etab[entry, E_FEEDBACK]:
            st[ST_STALE] += 1
        return
    slot = etab[entry, E_SLOT]
    if slot >= 0 and seen[slot] != cycle:
        seen[slot] = cycle
        lane_state[lane, 0] -= 1
    i = etab[entry, E_DRIVE]
    if etab[entry, E_FEEDBACK] and not fresh[i]:
        fresh[i] = True
        lane_state[lane, 1] -= 1


@_jit
def take_frame(row, cid, length, stale, lane, cycle, lut, etab, seen, lane_state, fresh, st,
               statusword, counts, torque, inputs, extras):
    """One frame ``cid`` (SocketCAN flags included) of bus ``lane``: a TPDO of the table is taken
    (:func:`take_tpdo`) and F_TAKEN; a frame for Python (heartbeat, EMCY, SDO reply; an error frame,
    counted) F_HAND_OVER; anything else F_IGNORED.  The table is indexed by a ``can_id`` without
    flags only, so an extended, remote or error frame never matches a TPDO."""
    if cid < 0x800:
        entry = lut[lane, cid]
        if entry >= 0:
            take_tpdo(row, length, entry, stale, lane, cycle, etab, seen, lane_state, fresh, st,
                      statusword, counts, torque, inputs, extras)
            return F_TAKEN
        if entry == LUT_OTHER:
            return F_HAND_OVER
    elif cid & 0x20000000:          # an error frame: counted, decoded in Python
        st[ST_ERROR] += 1
        return F_HAND_OVER
    return F_IGNORED


@_jit
def arm_lane(lane, lane_state, lane_init):
    """Bus ``lane``'s TPDO counts for a SYNC: (due on every SYNC, mapping 0x6064) still to come."""
    lane_state[lane, 0] = lane_init[lane, 0]
    lane_state[lane, 1] = lane_init[lane, 1]


@_jit
def arm_sync(lane, fresh, lane_state, lane_init, sync_ns, scratch):
    """Bus ``lane``'s SYNC about to go: its pending/missing TPDO counts armed, its SYNC time noted
    (``sync_ns``: a frame the kernel received before it is stale); the first bus clears ``fresh``."""
    if lane == 0:
        fresh[:] = False
    arm_lane(lane, lane_state, lane_init)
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
                    home_switch, has_inputs, fresh, missed, home_bits):
    """Positions and velocities in SI units, the home switch (``home_bits``: per drive the mask of
    its bit of 0x60FD, then per drive the bits that are active low), ``missed``."""
    n = m_per_count.shape[0]
    for i in range(n):
        position_m[i] = counts[0, i] * m_per_count[i]
        if has_velocity:
            velocity_m_s[i] = counts[1, i] * m_per_count[i]
        if has_inputs:
            home_switch[i] = ((inputs[i] ^ home_bits[n + i]) & home_bits[i]) != 0
        missed[i] = 0 if fresh[i] else missed[i] + 1


@_jit
def collect_frames(fds, hdr, rx, lut, etab, seen, lane_state, cycle, deadline, st, others,
                   statusword, counts, torque, inputs, fresh, scratch, finish, m_per_count,
                   position_m, velocity_m_s, has_velocity, home_switch, has_inputs, missed,
                   stamped, ctl, sync_ns, home_bits, extras):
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
                stale = False
                if stamped:                     # an answer to an earlier SYNC
                    t = received_ns(hdr, ctl, k)
                    stale = 0 <= t < sync_ns[lane]
                if take_frame(rx[k], cid, length, stale, lane, cycle, lut, etab, seen, lane_state,
                              fresh, st, statusword, counts, torque, inputs, extras) == F_HAND_OVER:
                    others[nother] = k
                    nother += 1
            if nother > 0:
                st[ST_NOTHER] = nother
                return OTHERS
    st[ST_LANE] = fds.shape[0]
    if finish:
        finish_feedback(counts, m_per_count, position_m, velocity_m_s, has_velocity, inputs,
                        home_switch, has_inputs, fresh, missed, home_bits)
    return DONE


@_jit
def drain_frames(fds, hdr, rx, lut, etab, seen, lane_state, fresh, st, others, statusword,
                 counts, torque, inputs, extras):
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
                if take_frame(rx[k], cid, length, True, lane, -1, lut, etab, seen, lane_state,
                              fresh, st, statusword, counts, torque, inputs, extras) == F_HAND_OVER:
                    others[nother] = k
                    nother += 1
            if nother > 0:
                st[ST_NOTHER] = nother
                return OTHERS
            if r < rows:
                break
    st[ST_LANE] = fds.shape[0]
    return DONE


__all__ = ["sendmmsg_fd", "recvmmsg_fd", "reset_control", "received_ns", "wait_readable", "torque_permille", "put16", "send_all", "real32", "extra_value", "decode", "frame_fields", "take_tpdo", "take_frame", "arm_lane", "arm_sync", "sync_frames", "pack_commands", "commands_frames", "commands_sync_frames", "finish_feedback", "collect_frames", "drain_frames"]
