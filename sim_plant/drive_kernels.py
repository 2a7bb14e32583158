"""Compiled (numba) SYNC of a bank of simulated CiA 402 drives (:mod:`sim_plant.drivebank`): the
one implementation of what a simulated drive does at a SYNC (``tests/oracles/sim_drive.py`` is its
Python reference, held to it frame by frame by tests/test_drive_bank.py).  One cohesive kernel set
(the SYNC, its frames, and the raw bus's receive side that answers SYNCs in the same call), kept in
one module over the 500 lines of docs/CONVENTIONS.md: the kernels share one array layout and call
each other inline, and numba's cache knows a callee in another module as it was first compiled.

At each SYNC, per drive: the RPDOs received since the last SYNC latched and decoded (each RPDO's
objects by a table of byte offset, size, sign and target column; the controlword through the 402
state machine, the mode of operation 0x6060 by :func:`request_mode`, as an SDO download of it),
the 402 state machine, homing on the current position, the software position
limit, following error and over-current monitors, the position in counts (or the held reading of a
frozen encoder), and the TPDOs (any of the live objects ``TPDO_OBJECT``, or a stored object of the
dictionary, ``O_STORED``, up to ``MAX_OBJ`` per PDO)
and EMCYs packed as SocketCAN frames into the rows of the plant's raw batch
(``sim_plant.rawbatch.RawBatch``) or of the bank's own buffer.  Injected faults are columns too: a
muted drive's frames are not written; a drop counter, or a drop rate drawn from the drive's
Mersenne Twister (:func:`draw`: Python's ``random.Random``, from the state the fault's generator
had), leaves a SYNC's TPDOs unsent.

Layouts (one row per drive; :class:`sim_plant.drivebank.DriveBank` owns the arrays):

- ``ist`` int64 (n, N_INT): the columns ``C_*`` below (state code ``S_*``, mode, controlword, ...,
  the injected faults' mute flag, drop count, frozen flag and held reading, the RPDOs' reception
  counter and how many were latched);
- ``fst`` float64 (n, N_FLOAT): ``F_SAT`` seconds at saturation, ``F_CPM`` counts per metre times
  the direction, ``F_RATED`` rated force in N, ``F_DROP_RATE`` the probability of a dropped SYNC;
- ``par`` int64 (n, N_PAR): the parameters read on every SYNC (0x605A, 0x607D:1/2, 0x6065,
  0x6098, 0x607C) and the supported drive modes 0x6502 (what a mode request is checked against);
- ``rx`` uint8 (n, MAX_RPDO, 128): per RPDO the pending data (0..63) and the latched one's (64..127);
- ``rpdo`` int64 (n, MAX_RPDO, RP_COLS): per RPDO its COB-ID (-1: unused), length, number of
  decoded objects, pending and latched lengths (-1: none) and their order of reception, whether
  one was applied since the mapping, and per object its byte offset, size, whether it is signed
  and its target column (``RPDO_TARGET``);
- ``mt`` int64 (n, MT_WORDS): the drop rate's generator, MT19937's 624 words and its position;
- ``tpdo`` int64 (n, MAX_TPDO, T_COLS): per TPDO whether it is used, transmission type, COB-ID, data
  length, CAN FD flags, whether it is CAN FD, the number of objects and per object its code
  (``O_*``), byte offset, size and, for a stored object (``O_STORED``), its dictionary value (the
  little-endian bytes as an integer) and the RPDO data it was last received in (``rpdo << 8 |
  byte offset``, -1: no RPDO maps it), which holds once that RPDO was applied (``RP_SEEN``).
"""

from __future__ import annotations

import numba
import numpy as np

from drivers.batchio import ST_SIZE, recvmmsg_fd, send_all
from drivers.syscalls import EAGAIN as EAGAIN_, EINTR as EINTR_, _ptr
from sim_plant.kernels import measure, step as plant_step

# state codes (ist[:, C_STATE])
S_NRTSO, S_SOD, S_RTSO, S_SO, S_OE, S_QS, S_FRA, S_FAULT = range(8)
#: statusword per state code (sim_plant.drives._SW)
SW_BY_CODE = np.array([0x00, 0x40, 0x31, 0x33, 0x37, 0x17, 0x1F, 0x08], dtype=np.int64)

(C_STATE, C_MODE, C_CW, C_TT, C_APPLIED, C_RAW, C_PREV, C_VEL, C_SHIFT, C_HOMED, C_HOMING, C_HOLD,
 C_ERRC, C_ERRR, C_INPUTS, C_SYNC, C_NMT, C_SWDEAD, C_MAXP, C_NODE, C_MUTE, C_DROP, C_FROZEN,
 C_FROZEN_COUNTS, C_RSEQ, C_NLATCHED, C_NRPDO, C_SWMASK, C_SWINV) = range(29)
N_INT = 29
F_SAT, F_CPM, F_RATED, F_DROP_RATE = range(4)
N_FLOAT = 4
P_QSO, P_LIM_LO, P_LIM_HI, P_FOLLOW, P_METHOD, P_HOME_OFFSET, P_MODES = range(7)
N_PAR = 7
#: objects of one PDO at most (CiA 301: 0x1600/0x1A00 sub-index 0 up to 8)
MAX_OBJ = 8
T_USED, T_EVERY, T_COB, T_LEN, T_FLAGS, T_FD, T_NOBJ, T_OBJ = range(8)
#: columns per TPDO object: code, byte offset, size, dictionary value, RPDO source (O_STORED)
T_PER = 5
T_COLS = T_OBJ + T_PER * MAX_OBJ
#: TPDO object codes: statusword, position, velocity, torque actual, digital inputs, mode display,
#: error register, error code, controlword (the objects a drive serves live, SimDrive._live)
(O_STATUSWORD, O_POSITION, O_VELOCITY, O_TORQUE, O_INPUTS, O_MODE, O_ERROR_REGISTER, O_ERROR_CODE,
 O_CONTROLWORD) = range(1, 10)
#: a TPDO object the drive holds as written (its dictionary's value, or the RPDO's that last
#: carried it), e.g. the digital outputs 0x60FE:01
O_STORED = 10
TPDO_OBJECT = {0x6041: O_STATUSWORD, 0x6064: O_POSITION, 0x606C: O_VELOCITY, 0x6077: O_TORQUE,
               0x60FD: O_INPUTS, 0x6061: O_MODE, 0x1001: O_ERROR_REGISTER, 0x603F: O_ERROR_CODE,
               0x6040: O_CONTROLWORD}
MAX_TPDO = 4
#: RPDOs of one drive at most (0x1400..0x1403); a receiver's lookup value is drive << RPDO_SHIFT | RPDO
MAX_RPDO, RPDO_SHIFT = 4, 2
(RP_COB, RP_SIZE, RP_NOBJ, RP_PLEN, RP_LLEN, RP_PSEQ, RP_LSEQ, RP_SEEN, RP_OBJ) = range(9)
RP_COLS = RP_OBJ + 4 * MAX_OBJ
#: the column an RPDO's object is decoded into (the controlword's: through the 402 state machine;
#: the mode's: through :func:`request_mode`);
#: the other objects an RPDO maps stay in its latched data, an SDO upload reads them there
#: (``RP_SEEN``: the RPDO was applied once since its mapping)
RPDO_TARGET = {0x6040: C_CW, 0x6071: C_TT, 0x6060: C_MODE}
RX_LATCHED = 64
#: MT19937: state words, then the position of the next (``random.Random.getstate()[1]``)
MT_N, MT_M = 624, 397
MT_WORDS = MT_N + 1

NMT_OPERATIONAL = 0x05
EMCY_OVER_CURRENT, EMCY_FOLLOWING_ERROR, EMCY_POSITION_LIMIT = 0x2310, 0x8611, 0x8612
ER_GENERIC, ER_CURRENT, ER_PROFILE = 0x01, 0x02, 0x20

CAN_MTU, CANFD_MTU, DATA_OFFSET = 16, 72, 8

_jit = numba.njit(cache=True)


@_jit
def _mt_word(mt, i):
    """The next 32-bit output of drive ``i``'s MT19937 (the twist of all 624 words when used up)."""
    k = mt[i, MT_N]
    if k >= MT_N:
        for j in range(MT_N):
            y = (mt[i, j] & 0x80000000) | (mt[i, (j + 1) % MT_N] & 0x7FFFFFFF)
            v = mt[i, (j + MT_M) % MT_N] ^ (y >> 1)
            if y & 1:
                v ^= 0x9908B0DF
            mt[i, j] = v
        k = 0
    mt[i, MT_N] = k + 1
    y = mt[i, k]
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y & 0xFFFFFFFF


@_jit
def draw(mt, i):
    """The next number in [0, 1) of drive ``i``'s generator, as ``random.Random.random``."""
    a = _mt_word(mt, i) >> 5
    b = _mt_word(mt, i) >> 6
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@_jit
def _row(rows, iov, cnt, fd, hdr_address, st):
    """The next free row (flushing the batch first when it is full, as ``RawBatch.add`` does):
    (row index, count), or (-1, -1) when the flush failed (st: errno, index)."""
    c = cnt[0]
    if c == rows.shape[0]:
        if fd < 0:
            return -1, -1
        cnt[0] = 0
        cnt[1] = c
        if send_all(fd, hdr_address, 0, c, st) < 0:
            return -1, -1
        c = 0
    cnt[0] = c + 1
    return c, c


@_jit
def _header(r, cid, n, flags, is_fd, iov, k):
    r[0] = cid & 0xFF
    r[1] = (cid >> 8) & 0xFF
    r[2] = (cid >> 16) & 0xFF
    r[3] = (cid >> 24) & 0xFF
    r[4] = n
    r[5] = flags if is_fd else 0
    r[6] = 0
    r[7] = 0
    if is_fd:
        iov[k] = CANFD_MTU
    else:
        for b in range(DATA_OFFSET + n, CAN_MTU):
            r[b] = 0
        iov[k] = CAN_MTU


@_jit
def _emcy(ist, i, code, rows, iov, cnt, fd, hdr_address, st):
    """An EMCY: 0x080 + node, <HB5x> code, error register (0 with code 0); none from a muted drive."""
    if ist[i, C_MUTE]:
        return True
    k, _ = _row(rows, iov, cnt, fd, hdr_address, st)
    if k < 0:
        return False
    r = rows[k]
    _header(r, 0x080 + ist[i, C_NODE], 8, 0, False, iov, k)
    er = ist[i, C_ERRR] if code else 0
    r[8] = code & 0xFF
    r[9] = (code >> 8) & 0xFF
    r[10] = er & 0xFF
    for b in range(11, 16):
        r[b] = 0
    return True


@_jit
def _fault(ist, i, code, register, rows, iov, cnt, fd, hdr_address, st):
    """A drive fault: FAULT REACTION ACTIVE, torque off, error code and register, its EMCY."""
    s = ist[i, C_STATE]
    if s == S_FAULT or s == S_FRA:
        return True
    ist[i, C_STATE] = S_FRA
    ist[i, C_APPLIED] = 0
    ist[i, C_ERRC] = code
    ist[i, C_ERRR] |= register | ER_GENERIC
    return _emcy(ist, i, code, rows, iov, cnt, fd, hdr_address, st)


@_jit
def _controlword(ist, fst, par, i, cw, rows, iov, cnt, fd, hdr_address, st):
    """A controlword: the 402 state machine's transitions, fault reset, homing on the current
    position (mode 6, methods 35/37)."""
    old = ist[i, C_CW]
    edge_reset = (cw & 0x80) != 0 and (old & 0x80) == 0
    edge_homing = (cw & 0x10) != 0 and (old & 0x10) == 0
    ist[i, C_CW] = cw
    s = ist[i, C_STATE]
    if s == S_FAULT:
        if edge_reset:
            ist[i, C_STATE] = S_SOD
            ist[i, C_ERRC] = 0
            ist[i, C_ERRR] = 0
            fst[i, F_SAT] = 0.0
            return _emcy(ist, i, 0, rows, iov, cnt, fd, hdr_address, st)
        return True
    if s == S_FRA or s == S_NRTSO:
        return True
    qso = par[i, P_QSO]
    if cw & 0x02 == 0:
        ist[i, C_STATE] = S_SOD
    elif cw & 0x06 == 0x02:
        if s == S_OE:
            ist[i, C_STATE] = S_QS if qso != 0 else S_SOD
        elif s == S_RTSO or s == S_SO:
            ist[i, C_STATE] = S_SOD
    elif cw & 0x87 == 0x06:
        if s == S_SOD or s == S_SO or s == S_OE:
            ist[i, C_STATE] = S_RTSO
    elif cw & 0x8F == 0x07:
        if s == S_RTSO or s == S_OE:
            ist[i, C_STATE] = S_SO
    elif cw & 0x8F == 0x0F:
        if s == S_RTSO:
            ist[i, C_STATE] = S_SO
        elif s == S_SO:
            ist[i, C_STATE] = S_OE
            ist[i, C_HOLD] = ist[i, C_RAW] + ist[i, C_SHIFT]
        elif s == S_QS and 5 <= qso <= 8:
            ist[i, C_STATE] = S_OE
    if ist[i, C_STATE] == S_OE and ist[i, C_MODE] == 6 and edge_homing:
        method = par[i, P_METHOD]
        if method == 35 or method == 37:
            ist[i, C_SHIFT] = par[i, P_HOME_OFFSET] - ist[i, C_RAW]
            ist[i, C_HOLD] = ist[i, C_RAW] + ist[i, C_SHIFT]
            ist[i, C_HOMED] = 1
            ist[i, C_HOMING] = 1
        else:
            ist[i, C_HOMING] = -1
    return True


@_jit
def request_mode(ist, par, i, mode):
    """Drive ``i`` asked for mode of operation ``mode`` by an RPDO's 0x6060: a mode it announces in
    0x6502 (6 homing, bit 5; 10 cyclic synchronous torque, bit 9) becomes its mode (0x6061), a new
    one with the homing reset and the position held where it is, as an SDO download of 0x6060 does
    (``SimDrive._request_mode``); any other is refused (False), the mode kept, as that download
    is refused."""
    modes = par[i, P_MODES]
    if not ((mode == 6 and modes >> 5 & 1) or (mode == 10 and modes >> 9 & 1)):
        return False
    if mode != ist[i, C_MODE]:
        ist[i, C_MODE] = mode
        ist[i, C_HOMING] = 0
        ist[i, C_HOLD] = ist[i, C_RAW] + ist[i, C_SHIFT]
    return True


@_jit
def _put(r, at, v, nbytes):
    for b in range(nbytes):
        r[at + b] = (v >> (8 * b)) & 0xFF


@_jit
def sync_drives(drives, ist, fst, par, rx, rpdo, tpdo, mt, dt, overcurrent_s, measured, switches,
                rows, iov, cnt, fd, hdr_address, st):
    """SYNC on one bus: latch, apply and answer for each of ``drives`` (global indices, in the
    bus's order); ``overcurrent_s``: ``SimDrive.OVERCURRENT_TIME_S``.  Frames go into ``rows``
    from row ``cnt[0]`` on (``iov[k]``: the row's length), flushed with ``sendmmsg`` on ``fd`` when
    full (``fd`` < 0: the rows never fill).  0, or -1 when a flush failed (st: errno, first frame
    not sent)."""
    for m in range(drives.shape[0]):
        i = drives[m]
        if ist[i, C_RSEQ]:
            # the RPDOs received since the last SYNC become the ones to apply (those latched before
            # and not applied, while the drive was not operational, are dropped)
            for j in range(ist[i, C_NRPDO]):
                n = rpdo[i, j, RP_PLEN]
                if n >= 0:
                    for b in range(n):
                        rx[i, j, RX_LATCHED + b] = rx[i, j, b]
                    rpdo[i, j, RP_LSEQ] = rpdo[i, j, RP_PSEQ]
                rpdo[i, j, RP_LLEN] = n
                rpdo[i, j, RP_PLEN] = -1
            ist[i, C_NLATCHED] = ist[i, C_RSEQ]
            ist[i, C_RSEQ] = 0
        if ist[i, C_NMT] != NMT_OPERATIONAL:
            continue
        nl = ist[i, C_NLATCHED]
        if nl:                                  # in the order they were received
            nr = ist[i, C_NRPDO]
            for q in range(nl):
                for j in range(nr):
                    if rpdo[i, j, RP_LLEN] < 0 or rpdo[i, j, RP_LSEQ] != q:
                        continue
                    if rpdo[i, j, RP_LLEN] < rpdo[i, j, RP_SIZE]:
                        continue                # shorter than its mapping: ignored
                    rpdo[i, j, RP_SEEN] = 1
                    for o in range(rpdo[i, j, RP_NOBJ]):
                        at = RP_OBJ + 4 * o
                        base, size = RX_LATCHED + rpdo[i, j, at], rpdo[i, j, at + 1]
                        v = np.int64(rx[i, j, base])
                        if size > 1:
                            v |= np.int64(rx[i, j, base + 1]) << 8
                            if size > 2:
                                v |= (np.int64(rx[i, j, base + 2]) << 16) | (np.int64(rx[i, j, base + 3]) << 24)
                        if rpdo[i, j, at + 2]:
                            top = np.int64(1) << (8 * size - 1)
                            if v >= top:
                                v -= top << 1
                        target = rpdo[i, j, at + 3]
                        if target == C_CW:
                            if not _controlword(ist, fst, par, i, v, rows, iov, cnt, fd, hdr_address, st):
                                return -1
                        elif target == C_MODE:
                            request_mode(ist, par, i, v)
                        else:
                            ist[i, target] = v
            for j in range(nr):
                rpdo[i, j, RP_LLEN] = -1
            ist[i, C_NLATCHED] = 0
        s = ist[i, C_STATE]
        if s == S_FRA:
            s = S_FAULT
            ist[i, C_STATE] = s
        elif s == S_QS and (par[i, P_QSO] == 1 or par[i, P_QSO] == 2):
            s = S_SOD
            ist[i, C_STATE] = s
        shift = ist[i, C_SHIFT]
        prev = ist[i, C_RAW] + shift
        ist[i, C_PREV] = prev
        raw = np.int64(np.rint(measured[i] * fst[i, F_CPM]))
        ist[i, C_RAW] = raw
        if ist[i, C_FROZEN]:                    # the encoder reads what it read
            shift = ist[i, C_FROZEN_COUNTS] - raw
            ist[i, C_SHIFT] = shift
        pos = raw + shift
        ist[i, C_VEL] = np.int64(np.rint((pos - prev) / dt)) if dt > 0 else 0
        # the home switch on its bit of 0x60FD (drives.*.home_switch), inverted when active low
        ist[i, C_INPUTS] = (ist[i, C_SWMASK] if switches[i] and not ist[i, C_SWDEAD] else 0) ^ ist[i, C_SWINV]
        if s != S_FAULT:
            # the monitors: software position limit (once homed), following error (mode 6)
            if s == S_OE:
                p = ist[i, C_RAW] + ist[i, C_SHIFT]
                limited = False
                if ist[i, C_HOMED]:
                    lo, hi = par[i, P_LIM_LO], par[i, P_LIM_HI]
                    if lo < hi and not lo <= p <= hi:
                        if not _fault(ist, i, EMCY_POSITION_LIMIT, ER_PROFILE, rows, iov, cnt, fd,
                                      hdr_address, st):
                            return -1
                        limited = True
                if not limited and ist[i, C_MODE] == 6 and abs(p - ist[i, C_HOLD]) > par[i, P_FOLLOW]:
                    if not _fault(ist, i, EMCY_FOLLOWING_ERROR, ER_PROFILE, rows, iov, cnt, fd,
                                  hdr_address, st):
                        return -1
            s = ist[i, C_STATE]
        if s == S_OE and ist[i, C_MODE] == 10:
            target = ist[i, C_TT]
            mx = ist[i, C_MAXP]
            tq = mx if target > mx else (-mx if target < -mx else target)
            fst[i, F_SAT] = fst[i, F_SAT] + dt if (target if target >= 0 else -target) >= mx else 0.0
            if fst[i, F_SAT] > overcurrent_s:
                if not _fault(ist, i, EMCY_OVER_CURRENT, ER_CURRENT, rows, iov, cnt, fd, hdr_address, st):
                    return -1
                tq = 0
            ist[i, C_APPLIED] = tq if ist[i, C_STATE] == S_OE else 0
        else:
            ist[i, C_APPLIED] = 0
            fst[i, F_SAT] = 0.0
        count = ist[i, C_SYNC] + 1
        ist[i, C_SYNC] = count
        if ist[i, C_DROP] > 0:                  # this SYNC's TPDOs dropped
            ist[i, C_DROP] -= 1
            continue
        rate = fst[i, F_DROP_RATE]
        if rate > 0.0 and draw(mt, i) < rate:
            continue
        if ist[i, C_MUTE]:
            continue
        for j in range(tpdo.shape[1]):
            if tpdo[i, j, T_USED] == 0:
                continue
            every = tpdo[i, j, T_EVERY]
            if every != 1 and count % every:
                continue
            k, _ = _row(rows, iov, cnt, fd, hdr_address, st)
            if k < 0:
                return -1
            r = rows[k]
            n = tpdo[i, j, T_LEN]
            is_fd = tpdo[i, j, T_FD] != 0
            _header(r, tpdo[i, j, T_COB], n, tpdo[i, j, T_FLAGS], is_fd, iov, k)
            used = 0
            for o in range(tpdo[i, j, T_NOBJ]):
                at = T_OBJ + T_PER * o
                code = tpdo[i, j, at]
                size = tpdo[i, j, at + 2]
                if code == O_STATUSWORD:
                    s = ist[i, C_STATE]
                    v = SW_BY_CODE[s] | 0x0200
                    if ist[i, C_MODE] == 6 and s == S_OE:
                        if ist[i, C_HOMING] == 1:
                            v |= 0x1400
                        elif ist[i, C_HOMING] == -1:
                            v |= 0x2000
                elif code == O_POSITION:
                    v = ist[i, C_RAW] + ist[i, C_SHIFT]
                elif code == O_VELOCITY:
                    v = ist[i, C_VEL]
                elif code == O_TORQUE:
                    v = ist[i, C_APPLIED]
                elif code == O_INPUTS:
                    v = ist[i, C_INPUTS]
                elif code == O_MODE:
                    v = ist[i, C_MODE]
                elif code == O_ERROR_REGISTER:
                    v = ist[i, C_ERRR]
                elif code == O_ERROR_CODE:
                    v = ist[i, C_ERRC]
                elif code == O_STORED:
                    src = tpdo[i, j, at + 4]
                    if src >= 0 and rpdo[i, src >> 8, RP_SEEN]:
                        base = RX_LATCHED + (src & 0xFF)
                        v = 0
                        for b in range(size):
                            v |= np.int64(rx[i, src >> 8, base + b]) << (8 * b)
                    else:
                        v = tpdo[i, j, at + 3]
                else:
                    v = ist[i, C_CW]
                _put(r, DATA_OFFSET + tpdo[i, j, at + 1], v, size)
                used += size
            for b in range(DATA_OFFSET + used, DATA_OFFSET + n):
                r[b] = 0
    return 0


@_jit
def forces(ist, fst, direction, force, brakes):
    """Every drive's force along its joint axis (N) and whether its brake holds (not OPERATION
    ENABLED in mode 10) into ``force``/``brakes``."""
    for i in range(ist.shape[0]):
        force[i] = ist[i, C_APPLIED] * fst[i, F_RATED] * 1e-3 * direction[i]
        brakes[i] = not (ist[i, C_STATE] == S_OE and ist[i, C_MODE] == 10)


# ---------------------------------------------------------------------- receiving a raw bus
DRAIN_DONE, DRAIN_OTHER, DRAIN_INTERRUPTED, DRAIN_FAILED = 0, 1, 2, -1
#: :func:`drain_port`'s own outcomes: the SYNC's sample is not finite (the dynamics diverged), a
#: flush of its TPDOs failed (the batch's st: errno; cnt[1]: the frames it tried)
DRAIN_DIVERGED, DRAIN_SEND_FAILED = -2, -3
#: (internal) a SYNC for :func:`drain_port` to answer
_DRAIN_SYNC = 3
#: ``drain_rpdos`` state: next row, rows received, frames handled (added up), errno, row for
#: Python; :func:`drain_port`'s SYNCs answered (added up) and how many more it may answer
R_POS, R_COUNT, R_HANDLED, R_ERRNO, R_ROW, R_SYNCS, R_BUDGET = range(7)
R_SIZE = 7
MSG_LEN_WORD, MMSGHDR_WORDS = 14, 16
SYNC_COB_ID = 0x080


@_jit
def drain_rpdos(fd, hdr32, hdr_address, rows, state, lut, all_other, ist, rx, rpdo):
    """Read bus ``fd`` until nothing waits (``recvmmsg``, MSG_DONTWAIT, into ``rows``): each RPDO
    of a drive (``lut[can_id]`` >= 0: drive << RPDO_SHIFT | its RPDO) is stored as that RPDO's
    pending data, as ``BankDrive.on_rpdo`` stores one handed to Python; at any other frame (``all_other``: every frame) DRAIN_OTHER with
    state[R_ROW] the row for Python, then call again.  DRAIN_DONE when the socket is empty: a
    recvmmsg that filled fewer rows than it had found it empty (no second call to hear EAGAIN; a
    frame that comes after is the next drain's), DRAIN_INTERRUPTED (a signal: call again),
    DRAIN_FAILED (state[R_ERRNO])."""
    return _drain_rows(fd, hdr32, hdr_address, rows, state, lut, all_other, ist, rx, rpdo, False)


@numba.njit(cache=True, inline="always")
def _drain_rows(fd, hdr32, hdr_address, rows, state, lut, all_other, ist, rx, rpdo, syncs):
    """:func:`drain_rpdos`; with ``syncs`` a SYNC (while state[R_BUDGET] > 0) is counted handled
    and returned as _DRAIN_SYNC instead of DRAIN_OTHER."""
    n_rows = rows.shape[0]
    while True:
        if state[R_POS] >= state[R_COUNT]:
            short = 0 < state[R_COUNT] < n_rows
            state[R_POS] = 0
            state[R_COUNT] = 0
            if short:
                return DRAIN_DONE
            r = recvmmsg_fd(fd, hdr_address, n_rows)
            if r < 0:
                e = -r
                if e == EAGAIN_:
                    return DRAIN_DONE
                if e == EINTR_:
                    return DRAIN_INTERRUPTED
                state[R_ERRNO] = e
                return DRAIN_FAILED
            state[R_COUNT] = r
        k = state[R_POS]
        state[R_POS] = k + 1
        row = rows[k]
        cid = (np.int64(row[0]) | (np.int64(row[1]) << 8) | (np.int64(row[2]) << 16)
               | (np.int64(row[3]) << 24))
        length = np.int64(row[4]) if np.int64(hdr32[k * MMSGHDR_WORDS + MSG_LEN_WORD]) >= CAN_MTU else 0
        code = lut[cid] if (cid < 0x800 and not all_other) else -1
        if code < 0:
            if syncs and cid == SYNC_COB_ID and not all_other and state[R_BUDGET] > 0:
                state[R_HANDLED] += 1
                return _DRAIN_SYNC
            state[R_ROW] = k
            return DRAIN_OTHER
        state[R_HANDLED] += 1
        i, j = code >> RPDO_SHIFT, code & (MAX_RPDO - 1)
        if ist[i, C_NMT] == NMT_OPERATIONAL:
            n = min(length, CANFD_MTU - DATA_OFFSET)
            for b in range(n):
                rx[i, j, b] = row[DATA_OFFSET + b]
            if rpdo[i, j, RP_PLEN] < 0:              # its place in the order of reception
                rpdo[i, j, RP_PSEQ] = ist[i, C_RSEQ]
                ist[i, C_RSEQ] += 1
            rpdo[i, j, RP_PLEN] = n


# ---------------------------------------------------------------------- a lockstep port in one call
#: :func:`drain_port`'s context (int64; :class:`sim_plant.rawreceiver.RawReceiver`): addresses, then sizes
(X_RX_FD, X_RX_HDR, X_RX_ROWS, X_STATE, X_LUT, X_IST, X_FST, X_PAR, X_RX, X_RPDO, X_TPDO, X_MT,
 X_DRIVES, X_TX_FD, X_TX_HDR, X_TX_ROWS, X_TX_IOV, X_CNT, X_ST, X_Q, X_S, X_P, X_MEAS, X_HOME,
 X_SWITCH, X_R, X_NB, X_ND, X_NJ, X_NS, X_NP, X_TXR) = range(32)
X_SIZE = 32


@_jit
def drain_port(ctx, all_other, syncs, dt, overcurrent_s):
    """:func:`drain_rpdos` on one port that also answers its SYNCs (``syncs``; at most
    state[R_BUDGET] of them, each counted in state[R_SYNCS]) as ``SimPlant._on_sync`` does: the dynamics' encoder reading (:func:`sim_plant.kernels.measure`) and home switches
    sampled, then :func:`sync_drives` for the port's drives, TPDOs into the port's batch rows
    (``cnt[0]`` rows queued).  Returns as :func:`drain_rpdos`, or DRAIN_DIVERGED (a reading not
    finite, nothing answered) or DRAIN_SEND_FAILED (a full batch's flush failed)."""
    R, NB, ND, NJ = ctx[X_R], ctx[X_NB], ctx[X_ND], ctx[X_NJ]
    hdr32 = numba.carray(_ptr(ctx[X_RX_HDR]), (R * MMSGHDR_WORDS,), np.uint32)
    rows = numba.carray(_ptr(ctx[X_RX_ROWS]), (R, CANFD_MTU), np.uint8)
    state = numba.carray(_ptr(ctx[X_STATE]), (R_SIZE,), np.int64)
    lut = numba.carray(_ptr(ctx[X_LUT]), (0x800,), np.int64)
    ist = numba.carray(_ptr(ctx[X_IST]), (NB, N_INT), np.int64)
    rx = numba.carray(_ptr(ctx[X_RX]), (NB, MAX_RPDO, 2 * RX_LATCHED), np.uint8)
    rpdo = numba.carray(_ptr(ctx[X_RPDO]), (NB, MAX_RPDO, RP_COLS), np.int64)
    while True:
        r = _drain_rows(ctx[X_RX_FD], hdr32, ctx[X_RX_HDR], rows, state, lut, all_other, ist, rx,
                        rpdo, syncs)
        if r != _DRAIN_SYNC:
            return r
        q = numba.carray(_ptr(ctx[X_Q]), (NJ,), np.float64)
        S = numba.carray(_ptr(ctx[X_S]), (ctx[X_NS],), np.float64)
        P = numba.carray(_ptr(ctx[X_P]), (ctx[X_NP],), np.float64)
        if not measure(q, S, P, NJ):
            return DRAIN_DIVERGED
        home = numba.carray(_ptr(ctx[X_HOME]), (NJ,), np.float64)
        switches = numba.carray(_ptr(ctx[X_SWITCH]), (NJ,), np.bool_)
        for j in range(NJ):
            switches[j] = q[j] > home[j]
        TXR = ctx[X_TXR]
        iov = numba.carray(_ptr(ctx[X_TX_IOV]), (TXR, 2), np.uint64)
        if sync_drives(numba.carray(_ptr(ctx[X_DRIVES]), (ND,), np.int64), ist,
                       numba.carray(_ptr(ctx[X_FST]), (NB, N_FLOAT), np.float64),
                       numba.carray(_ptr(ctx[X_PAR]), (NB, N_PAR), np.int64), rx, rpdo,
                       numba.carray(_ptr(ctx[X_TPDO]), (NB, MAX_TPDO, T_COLS), np.int64),
                       numba.carray(_ptr(ctx[X_MT]), (NB, MT_WORDS), np.int64),
                       dt, overcurrent_s, numba.carray(_ptr(ctx[X_MEAS]), (NJ,), np.float64), switches,
                       numba.carray(_ptr(ctx[X_TX_ROWS]), (TXR, CANFD_MTU), np.uint8), iov[:, 1],
                       numba.carray(_ptr(ctx[X_CNT]), (2,), np.int64), ctx[X_TX_FD], ctx[X_TX_HDR],
                       numba.carray(_ptr(ctx[X_ST]), (ST_SIZE,), np.int64)) < 0:
            return DRAIN_SEND_FAILED
        state[R_SYNCS] += 1
        state[R_BUDGET] -= 1


@_jit
def sync_port(ctx, measured, switches, dt, overcurrent_s):
    """:func:`sync_drives` on the arrays of ``ctx`` (:func:`drain_port`'s layout: the bank's, the
    drives, the rows, iovecs, count and send state), by address, with the SYNC's sample
    (``measured``, ``switches``): a call that hands three arrays instead of seventeen."""
    NB, TXR = ctx[X_NB], ctx[X_TXR]
    iov = numba.carray(_ptr(ctx[X_TX_IOV]), (TXR, 2), np.uint64)
    return sync_drives(numba.carray(_ptr(ctx[X_DRIVES]), (ctx[X_ND],), np.int64),
                       numba.carray(_ptr(ctx[X_IST]), (NB, N_INT), np.int64),
                       numba.carray(_ptr(ctx[X_FST]), (NB, N_FLOAT), np.float64),
                       numba.carray(_ptr(ctx[X_PAR]), (NB, N_PAR), np.int64),
                       numba.carray(_ptr(ctx[X_RX]), (NB, MAX_RPDO, 2 * RX_LATCHED), np.uint8),
                       numba.carray(_ptr(ctx[X_RPDO]), (NB, MAX_RPDO, RP_COLS), np.int64),
                       numba.carray(_ptr(ctx[X_TPDO]), (NB, MAX_TPDO, T_COLS), np.int64),
                       numba.carray(_ptr(ctx[X_MT]), (NB, MT_WORDS), np.int64),
                       dt, overcurrent_s, measured, switches,
                       numba.carray(_ptr(ctx[X_TX_ROWS]), (TXR, CANFD_MTU), np.uint8), iov[:, 1],
                       numba.carray(_ptr(ctx[X_CNT]), (2,), np.int64), ctx[X_TX_FD], ctx[X_TX_HDR],
                       numba.carray(_ptr(ctx[X_ST]), (ST_SIZE,), np.int64))


#: :func:`forces_step`'s context (int64; ``SimPlant._step``): addresses, then sizes
(Y_IST, Y_FST, Y_DIRECTION, Y_FORCE, Y_BRAKES, Y_JAMMED, Y_S, Y_P, Y_NB, Y_NJ, Y_NS, Y_NP) = range(12)
Y_SIZE = 12


@_jit
def forces_step(ctx, any_jam, steps):
    """``SimPlant._step`` with the bank and compiled dynamics: every drive's force and brake
    (:func:`forces`; a jammed carriage braked too), then ``steps`` plant steps
    (:func:`sim_plant.kernels.step`).  Returns ``steps``, or minus the steps done when the last of
    them diverged (the rest not done)."""
    NB, NJ = ctx[Y_NB], ctx[Y_NJ]
    force = numba.carray(_ptr(ctx[Y_FORCE]), (NJ,), np.float64)
    brakes = numba.carray(_ptr(ctx[Y_BRAKES]), (NJ,), np.bool_)
    forces(numba.carray(_ptr(ctx[Y_IST]), (NB, N_INT), np.int64),
           numba.carray(_ptr(ctx[Y_FST]), (NB, N_FLOAT), np.float64),
           numba.carray(_ptr(ctx[Y_DIRECTION]), (NB,), np.float64), force, brakes)
    if any_jam:
        jammed = numba.carray(_ptr(ctx[Y_JAMMED]), (NJ,), np.bool_)
        for i in range(NJ):
            brakes[i] = brakes[i] or jammed[i]
    S = numba.carray(_ptr(ctx[Y_S]), (ctx[Y_NS],), np.float64)
    P = numba.carray(_ptr(ctx[Y_P]), (ctx[Y_NP],), np.float64)
    for k in range(steps):
        if not plant_step(S, P, force, brakes, NJ):
            return -(k + 1)
    return steps
