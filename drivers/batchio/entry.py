"""The codec's entry points: each kernel of :mod:`drivers.batchio.kernels` on one context array
(:data:`drivers.batchio.abi.CONTEXT_ARRAYS`: sizes, then the addresses of every array) instead of
some 25 array arguments, since numba's dispatcher checks each argument on every call; and the one
signature each is compiled for.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import types as nt

from drivers.batchio.abi import (
    A_COUNTS,
    A_ETAB,
    A_EXTRAS,
    A_FRAME,
    A_FRESH,
    A_HOME_BITS,
    A_HOME_SWITCH,
    A_INPUTS,
    A_LANE_FIRST,
    A_LANE_INIT,
    A_LANE_STATE,
    A_LAST_CW,
    A_LUT,
    A_M_PER_COUNT,
    A_MAXP,
    A_MISSED,
    A_OTHERS,
    A_POSITION_M,
    A_PPN,
    A_RTAB,
    A_RX,
    A_RX_CTL,
    A_RX_FDS,
    A_RX_HDR,
    A_SCRATCH,
    A_SEEN,
    A_ST,
    A_STATUSWORD,
    A_SYNC_NS,
    A_TORQUE,
    A_TORQUE_FB,
    A_TX_FDS,
    A_TX_FRAMES,
    A_TX_HDR,
    A_VELOCITY_M_S,
    C_E,
    C_HAS_INPUTS,
    C_HAS_VELOCITY,
    C_K,
    C_L,
    C_N,
    C_R,
    C_S,
    C_STAMPED,
    C_TX_BYTES,
    C_X,
    DONE,
    E_COLS,
    FAILED,
    FAILED_COMMANDS,
    FAILED_DRAIN,
    FAILED_SYNC,
    MMSGHDR_WORDS,
    R_COLS,
    ST_HANDLED,
    ST_INDEX,
    ST_LANE,
    ST_SIZE,
)
from drivers.batchio.kernels import (
    arm_lane,
    collect_frames,
    commands_frames,
    commands_sync_frames,
    drain_frames,
    finish_feedback,
    pack_commands,
    sync_frames,
    take_frame,
)
from drivers.canframe import CANFD_MTU
from drivers.syscalls import (
    CONTROLLEN,
    _ptr,
)

_jit = numba.njit(cache=True)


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
        ctx[C_STAMPED] != 0, _i64x2(ctx, A_RX_CTL, K, CONTROLLEN // 8), _i64(ctx, A_SYNC_NS, L),
        _u32(ctx, A_HOME_BITS, 2 * N), _f64(ctx, A_EXTRAS, ctx[C_X]))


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
        _i64x2(ctx, A_ETAB, E, E_COLS), _i64(ctx, A_SEEN, ctx[C_S]), _i64x2(ctx, A_LANE_STATE, L, 2),
        _bool(ctx, A_FRESH, N), _i64(ctx, A_ST, ST_SIZE), _i64(ctx, A_OTHERS, K),
        _u16(ctx, A_STATUSWORD, N), _i64x2(ctx, A_COUNTS, 2, N), _i16(ctx, A_TORQUE_FB, N),
        _u32(ctx, A_INPUTS, N), _f64(ctx, A_EXTRAS, ctx[C_X]))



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


# ---- the frame path's entry points: the buses that go frame by frame (python-can ports, or raw
# ports with the batched path off) keep the same tables in a context of their own, without
# sockets (drivers.batchio.lanes.FrameLanes); the transport stays in Python, and every rule (decode,
# counters, force to per mille, the RPDO bytes, the feedback in SI units) is one of the kernels
# above.
@_jit
def frame_kernel(ctx, lane, cid, length, stale, cycle):
    """:func:`take_frame` of the frame in the context's frame row (its data at DATA_OFFSET) on bus
    ``lane`` of the context: F_TAKEN, F_HAND_OVER or F_IGNORED."""
    L, N = ctx[C_L], ctx[C_N]
    return take_frame(_u8(ctx, A_FRAME, CANFD_MTU), cid, length, stale, lane, cycle,
                      _i64x2(ctx, A_LUT, L, 0x800), _i64x2(ctx, A_ETAB, ctx[C_E], E_COLS),
                      _i64(ctx, A_SEEN, ctx[C_S]), _i64x2(ctx, A_LANE_STATE, L, 2),
                      _bool(ctx, A_FRESH, N), _i64(ctx, A_ST, ST_SIZE), _u16(ctx, A_STATUSWORD, N),
                      _i64x2(ctx, A_COUNTS, 2, N), _i16(ctx, A_TORQUE_FB, N),
                      _u32(ctx, A_INPUTS, N), _f64(ctx, A_EXTRAS, ctx[C_X]))


@_jit
def arm_kernel(ctx, clear_fresh):
    """Every bus of the context armed for a SYNC (:func:`arm_lane`); ``fresh`` cleared if asked."""
    L = ctx[C_L]
    if clear_fresh:
        _bool(ctx, A_FRESH, ctx[C_N])[:] = False
    lane_state, lane_init = _i64x2(ctx, A_LANE_STATE, L, 2), _i64x2(ctx, A_LANE_INIT, L, 2)
    for lane in range(L):
        arm_lane(lane, lane_state, lane_init)


@_jit
def pack_kernel(ctx, controlword, force):
    """:func:`pack_commands` into the context's RPDO rows (nothing sent)."""
    R, N = ctx[C_R], ctx[C_N]
    pack_commands(_u8(ctx, A_TX_FRAMES, ctx[C_TX_BYTES]), _i64x2(ctx, A_RTAB, R, R_COLS),
                  controlword, force, _f64(ctx, A_PPN, N), _f64(ctx, A_MAXP, N), _i64(ctx, A_LAST_CW, N),
                  _i64(ctx, A_TORQUE, N))


@_jit
def finish_kernel(ctx):
    """:func:`finish_feedback` on the context's arrays: positions and velocities in SI units, the
    home switch, ``missed``."""
    N = ctx[C_N]
    finish_feedback(_i64x2(ctx, A_COUNTS, 2, N), _f64(ctx, A_M_PER_COUNT, N),
                    _f64(ctx, A_POSITION_M, N), _f64(ctx, A_VELOCITY_M_S, N),
                    ctx[C_HAS_VELOCITY] != 0, _u32(ctx, A_INPUTS, N), _bool(ctx, A_HOME_SWITCH, N),
                    ctx[C_HAS_INPUTS] != 0, _bool(ctx, A_FRESH, N), _i64(ctx, A_MISSED, N),
                    _u32(ctx, A_HOME_BITS, 2 * N))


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
#: the frame path's entry points and their signatures (also the batched buses' frames handled
#: outside the cycle, CyclicCodec.handle)
FRAME_SIGNATURES = {
    frame_kernel: (_CTX, nt.int64, nt.int64, nt.int64, nt.boolean, nt.int64),
    arm_kernel: (_CTX, nt.boolean),
    pack_kernel: (_CTX, _IN_U16, _IN_F64),
    finish_kernel: (_CTX,),
}
SIGNATURES.update(FRAME_SIGNATURES)


__all__ = ["sync_kernel", "commands_kernel", "commands_sync_kernel", "collect_kernel", "drain_kernel", "end_cycle_kernel", "frame_kernel", "arm_kernel", "pack_kernel", "finish_kernel", "SIGNATURES", "FRAME_SIGNATURES"]
