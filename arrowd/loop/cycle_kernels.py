"""The cycle's own kernels (numba): the steady cycle's two fused calls, the sample load and the
telemetry row and status header writers, over one int64 *context* of array addresses (one
cohesive kernel set with its layouts; :mod:`arrowd.loop.steady` builds the contexts and calls
them).

- :func:`steady_control`: the joint state (``arrowd.control.kernels.joint_state``), the feedback
  counters, the trajectory's sample (:func:`load_sample`, the ring slot's tag checked after the
  copy), the controller (``pd_step`` / ``l1_step``) and the safety checks (``safety_check``) on
  its command;
- :func:`steady_publish`: the timing rings of the status block, the telemetry row and, when due,
  the status header: every cycle's publish, steady or not (``Publisher.publish``);
- :func:`load_sample`: a trajectory's row into the reference's buffers, for the steady path and
  for ``Reference._load``.

The kernels take one int64 context (addresses and sizes of arrays the objects own, which are never
reallocated), a float64 array of parameters and a small int64 array the cycle sets each cycle (the
row, the block): a call's cost grows with its count of arguments, so three instead of sixty.
"""

from __future__ import annotations

import numba
import numpy as np

from arrowd.control import kernels as K
from arrowd.control.codes import KIND_PD
from arrowd.loop.shared import HEADER, LAYOUT
from drivers.syscalls import address_pointer as _ptr

_jit = numba.njit(cache=True)

# ---------------------------------------------------------------------- layouts
# context (int64): sizes first, then addresses
(C_N, C_KIND, C_USE_R, C_M, C_RING, C_FB_LIMIT, C_SAT_LIMIT, C_TEL, C_TEL_CAP, C_TEL_WIDTH,
 C_STATUS_RING, C_TIMING_COUNT, C_RES_LIMIT,
 A_POS, A_FRESH, A_OFFSETS, A_Q, A_QDOT, A_VQPREV, A_VV, A_VIST, A_MISSING,
 A_QD, A_QDOTD, A_QDDOTD, A_YD, A_R, A_XD,
 A_PAR, A_IPAR, A_GP, A_IST, A_FST, A_RING_K, A_RING_V, A_EST, A_RHAT, A_FILT, A_THETA, A_TPAR,
 A_OUT, A_SAT, A_G, A_SATC, A_RESC, A_FORCE,
 A_TEL_HDR, A_TEL_SEQ, A_TEL_DATA, A_STATUS_HDR, A_COMPUTE_US, A_LATENCY_US,
 G_T, G_Q, G_QD, G_F, G_FB, G_AD, G_FF, G_XD, G_THETA_HAT, G_SIGMA_HAT, G_EST, G_EST_LEN,
 G_COMPUTE, G_LATENCY, G_CYCLE, C_EST_KIND, A_WAS_BRIDGED, A_POSE, A_BRIDGE_QDOTD, A_BRIDGE_QDDOTD,
 C_EXTRAS, A_EXTRAS, A_STATUS_EXTRAS, G_EXTRAS,
 N_CTX) = range(77)
# C_EXTRAS: the count of the drives' extra TPDO objects (A_EXTRAS: their values, the codec's
# feedback.extras), copied into the telemetry row at G_EXTRAS and into the status block's extras

# parameters (float64)
(F_INV_DT, F_ALPHA, F_KP, F_KD, F_R_GAIN, F_UNIT, F_LIM, F_LOW, F_HIGH, F_BASE, F_PER_SPEED, F_DT, F_RESIDUAL,
 N_FPAR) = range(14)

# per cycle (int64), set by the cycle: load a sample (else hold), its row, its block (-1: a whole
# trajectory, no tags), the ring's tags and slot, the cycle count, the periods since the last cycle
# (more than one after an overrun), whether q is bridged (a TPDO missing now or in the last cycle:
# Cycle._joint_state); for steady_publish whether the status header is due and what of it the cycle's
# Python holds (the state's and the controller's index, homed, the counters, the pose's source:
# the reference's X_d or the cycle's pose, whether a progress is shown) and whether the cycle
# controlled (its command's parts in the row, else zeros); last, per array of the sample (q, qdot,
# qddot, Y, R, X) its address and three strides in bytes (any layout)
(D_LOAD, D_ROW, D_BLOCK, D_TAGS, D_SLOT, D_CHECK_LIMITS, D_CYCLES, D_PERIODS, D_BRIDGE,
 D_HEADER, D_STATE, D_HOMED, D_CONTROLLER, D_OVERRUNS, D_MISSED, D_POSE_XD, D_PROGRESS, D_OUT,
 D_ARRAYS) = range(19)
N_DYN = D_ARRAYS + 6 * 4
# per cycle (float64): the timing of the cycle (for steady_publish), the progress shown
T_COMPUTE_US, T_LATENCY_US, T_PROGRESS_DONE, T_PROGRESS_TOTAL, N_TIMING = range(5)

# the status header's fields (arrowd.loop.shared.LAYOUT: offsets into the header)
(H_SEQ, H_STATE, H_HOMED, H_CONTROLLER, H_POSE, H_Q, H_FORCE, H_CYCLES, H_OVERRUNS, H_MISSED, H_RATE,
 H_T, H_DONE, H_TOTAL, H_THETA, H_SIGMA, H_THETA_U, H_HEARTBEAT, H_OFFSETS) = (
    LAYOUT[k][0] for k in ("seq", "state", "homed", "controller", "pose", "q", "force", "cycles",
                           "overruns", "missed_feedback", "rate_hz", "t_s", "progress_done",
                           "progress_total", "theta_hat", "sigma_hat", "Theta_hat", "heartbeat",
                           "offsets"))
H_THETA_LEN = LAYOUT["Theta_hat"][1]

#: steady_control's code besides arrowd.control.kernels' safety codes (OK, NON_FINITE, ...)
TORN = -1            #: the slot was rewritten while the sample was copied (a reference underrun)


@_jit
def _f1(a, n):
    return numba.carray(_ptr(a), (n,), np.float64)


@_jit
def _f2(a, n, m):
    return numba.carray(_ptr(a), (n, m), np.float64)


@_jit
def _i1(a, n):
    return numba.carray(_ptr(a), (n,), np.int64)


@_jit
def _b1(a, n):
    return numba.carray(_ptr(a), (n,), np.bool_)


@_jit
def _u1(a, n):
    return numba.carray(_ptr(a), (n,), np.uint64)


@_jit
def _at(src, base, a, j, i, c):
    """Element [j, i, c] of the sample's array ``a`` (0 q ... 5 X) through its strides (its address
    and three strides at ``src[base + 4 a:]``)."""
    d = base + 4 * a
    return numba.carray(_ptr(src[d] + j * src[d + 1] + i * src[d + 2] + c * src[d + 3]), (1,), np.float64)[0]


@_jit
def load_sample(src, base, j, q_d, qdot_d, qddot_d, Y_d, R, X_d):
    """Row ``j`` of a trajectory's (q, qdot, qddot, Y, R, X), their addresses and strides at
    ``src[base:base + 24]`` (:func:`sample_source`), into the reference's buffers: the sample load
    of ``Reference._load`` and of the steady path."""
    n = q_d.shape[0]
    for i in range(n):
        q_d[i] = _at(src, base, 0, j, i, 0)
        qdot_d[i] = _at(src, base, 1, j, i, 0)
        qddot_d[i] = _at(src, base, 2, j, i, 0)
        for c in range(4):
            Y_d[i, c] = _at(src, base, 3, j, i, c)
        for c in range(n):
            R[i, c] = _at(src, base, 4, j, i, c)
    for c in range(4):
        X_d[c] = _at(src, base, 5, j, c, 0)


@_jit
def steady_control(ctx, fpar, dyn):
    """One steady cycle from the feedback to the checked command: (code, 0-based drive).

    The kernels of ``Cycle._joint_state`` (``kernels.joint_state``: q, bridged with
    ``dyn[D_BRIDGE]``, and qdot over ``dyn[D_PERIODS]``), ``SafetyMonitor.count_feedback``, the
    sample load of ``Reference._load``, the controller's ``step`` (``kernels.pd_step`` or
    ``l1_step``) and ``SafetyMonitor.check`` (``kernels.safety_check``) in that order, on the
    objects' arrays.
    The cycle checked the sample's slot before (``RingTrajectory.locate``); the tag is checked
    again after the copy.  Codes: :data:`TORN` (q, qdot and the sample loaded, no command), else
    the safety check's code (``kernels.OK`` ...)."""
    n = ctx[C_N]
    load = dyn[D_LOAD] != 0
    block = dyn[D_BLOCK]
    pos = _f1(ctx[A_POS], n)
    off = _f1(ctx[A_OFFSETS], n)
    q = _f1(ctx[A_Q], n)
    qdot = _f1(ctx[A_QDOT], n)
    v = _f1(ctx[A_VV], n)
    q_prev = _f1(ctx[A_VQPREV], n)
    fresh = _b1(ctx[A_FRESH], n)
    q_d = _f1(ctx[A_QD], n)
    qdot_d = _f1(ctx[A_QDOTD], n)
    periods = dyn[D_PERIODS]
    bridge = dyn[D_BRIDGE] != 0                # along the last cycle's reference (homing: copied)
    K.joint_state(pos, off, fresh, bridge, True, fpar[F_DT], periods, q, qdot, _b1(ctx[A_WAS_BRIDGED], n),
                  _f1(ctx[A_BRIDGE_QDOTD], n), _f1(ctx[A_BRIDGE_QDDOTD], n), q_prev, v,
                  _i1(ctx[A_VIST], 1), fpar[F_INV_DT], fpar[F_ALPHA])
    K.count_feedback(fresh, _i1(ctx[A_MISSING], n), ctx[C_FB_LIMIT])   # the cycle checked: no fault
    Y_d = _f2(ctx[A_YD], n, 4)
    R = _f2(ctx[A_R], n, n)
    if load:
        load_sample(dyn, D_ARRAYS, dyn[D_ROW], q_d, qdot_d, _f1(ctx[A_QDDOTD], n), Y_d, R, _f1(ctx[A_XD], 4))
        if block >= 0 and _i1(dyn[D_TAGS], dyn[D_SLOT] + 1)[dyn[D_SLOT]] != block:
            return TORN, -1
    out = _f2(ctx[A_OUT], 5, n)
    sat = _b1(ctx[A_SAT], n)
    g = _f1(ctx[A_G], n)
    use_r = ctx[C_USE_R] != 0
    if ctx[C_KIND] == KIND_PD:
        K.pd_step(q, qdot, q_d, qdot_d, R, use_r, fpar[F_KP], fpar[F_KD], fpar[F_R_GAIN], fpar[F_UNIT],
                  fpar[F_LIM], out, sat, g)
    else:
        m = ctx[C_M]
        cap = ctx[C_RING]
        K.l1_step(q, qdot, q_d, qdot_d, Y_d, R, use_r, _f1(ctx[A_PAR], K.N_L1_PAR), _i1(ctx[A_IPAR], 4),
                  _f1(ctx[A_GP], n), _i1(ctx[A_IST], 4), _f1(ctx[A_FST], 1), _i1(ctx[A_RING_K], cap),
                  _f1(ctx[A_RING_V], cap), _f2(ctx[A_EST], 2, n), _f1(ctx[A_RHAT], n),
                  _f2(ctx[A_FILT], 3, n), _f1(ctx[A_THETA], m), _f2(ctx[A_TPAR], 5, m), out, sat, g)
    force = _f1(ctx[A_FORCE], n)
    for i in range(n):
        force[i] = out[0, i]
    homed = dyn[D_CHECK_LIMITS] != 0           # limits and encoder consistency (R: a hold's or the sample's)
    bridged = False                            # a q extrapolated now: no consistency test, its count held
    for i in range(n):
        bridged |= not fresh[i]
    return K.safety_check(q, q_d, qdot_d, force, sat, True, homed, fpar[F_LOW], fpar[F_HIGH],
                          fpar[F_BASE], fpar[F_PER_SPEED], ctx[C_SAT_LIMIT], _i1(ctx[A_SATC], n), R,
                          homed, bridged, fpar[F_RESIDUAL], _i1(ctx[A_RESC], 1), ctx[C_RES_LIMIT])


@_jit
def _put(row, at, src, n):
    for i in range(n):
        row[at + i] = src[i]


@_jit
def steady_publish(ctx, fpar, dyn, timing):
    """The cycle's last phase (``Publisher.publish``, every cycle): the timing rings (as
    ``StatusBlock``'s rings), with a telemetry ring the cycle's row, and the status header
    when ``dyn[D_HEADER]`` (every ``status_every`` cycles and in any cycle with an event)."""
    ring = ctx[C_STATUS_RING]
    hdr = _f1(ctx[A_STATUS_HDR], ctx[C_TIMING_COUNT] + 1)
    k = np.int64(hdr[ctx[C_TIMING_COUNT]])
    i = k % ring
    _f1(ctx[A_COMPUTE_US], ring)[i] = timing[T_COMPUTE_US]
    _f1(ctx[A_LATENCY_US], ring)[i] = timing[T_LATENCY_US]
    hdr[ctx[C_TIMING_COUNT]] = k + 1
    if ctx[C_TEL] != 0:
        _row(ctx, fpar, dyn, timing)
    if dyn[D_HEADER]:
        _header(ctx, fpar, dyn, timing, _f1(ctx[A_STATUS_HDR], HEADER))


@_jit
def _estimates(ctx, fpar, buf, th_at, sg_at, est_at, est_len):
    """The controller's ``estimates_into(theta_hat, sigma_hat, Theta_hat)`` into ``buf`` at these
    offsets (a telemetry row or the status header): zeros for a PD, Theta_hat in newtons, padded
    with zeros to ``est_len``."""
    n = ctx[C_N]
    if ctx[C_EST_KIND] == KIND_PD:
        for i in range(n):
            buf[th_at + i] = 0.0
            buf[sg_at + i] = 0.0
    else:
        est = _f2(ctx[A_EST], 2, n)
        _put(buf, th_at, est[0], n)
        _put(buf, sg_at, est[1], n)
    m = ctx[C_M]
    theta = _f1(ctx[A_THETA], max(m, 1))
    for j in range(est_len):
        buf[est_at + j] = theta[j] * fpar[F_UNIT] if j < m else 0.0


@_jit
def _row(ctx, fpar, dyn, timing):
    """The cycle's telemetry row, written and committed as ``TelemetryRing.slot`` and ``commit``
    do: time, q, q_d, force, the command's parts, X_d, the estimates, the extra TPDO objects,
    timing, cycle."""
    n = ctx[C_N]
    cap = ctx[C_TEL_CAP]
    width = ctx[C_TEL_WIDTH]
    th = _u1(ctx[A_TEL_HDR], 8)
    seq = _u1(ctx[A_TEL_SEQ], cap)
    w = th[0]
    s = w % np.uint64(cap)
    seq[s] = np.uint64(2) * w + np.uint64(1)
    row = _f1(ctx[A_TEL_DATA] + np.int64(s) * width * 8, width)
    cycles = dyn[D_CYCLES]
    row[ctx[G_T]] = cycles * fpar[F_DT]
    _put(row, ctx[G_Q], _f1(ctx[A_Q], n), n)
    _put(row, ctx[G_QD], _f1(ctx[A_QD], n), n)
    _put(row, ctx[G_F], _f1(ctx[A_FORCE], n), n)
    if dyn[D_OUT]:                             # the command's parts, else zeros (no control)
        out = _f2(ctx[A_OUT], 5, n)
        _put(row, ctx[G_FB], out[1], n)
        _put(row, ctx[G_AD], out[2], n)
        _put(row, ctx[G_FF], out[3], n)
    else:
        for at in (ctx[G_FB], ctx[G_AD], ctx[G_FF]):
            for i in range(n):
                row[at + i] = 0.0
    _put(row, ctx[G_XD], _f1(ctx[A_XD], 4), 4)
    _estimates(ctx, fpar, row, ctx[G_THETA_HAT], ctx[G_SIGMA_HAT], ctx[G_EST], ctx[G_EST_LEN])
    nx = ctx[C_EXTRAS]
    if nx > 0:
        _put(row, ctx[G_EXTRAS], _f1(ctx[A_EXTRAS], nx), nx)
    row[ctx[G_COMPUTE]] = timing[T_COMPUTE_US]
    row[ctx[G_LATENCY]] = timing[T_LATENCY_US]
    row[ctx[G_CYCLE]] = cycles
    seq[s] = np.uint64(2) * w + np.uint64(2)
    th[0] = w + np.uint64(1)


@_jit
def _header(ctx, fpar, dyn, timing, hdr):
    """The status header (``arrowd.loop.shared.LAYOUT``) and the extra TPDO objects' values, under
    the status block's sequence lock."""
    n = ctx[C_N]
    hdr[H_SEQ] += 1.0
    hdr[H_STATE] = dyn[D_STATE]
    hdr[H_HOMED] = dyn[D_HOMED]
    hdr[H_CONTROLLER] = dyn[D_CONTROLLER]
    _put(hdr, H_POSE, _f1(ctx[A_XD] if dyn[D_POSE_XD] else ctx[A_POSE], 4), 4)
    _put(hdr, H_Q, _f1(ctx[A_Q], n), n)
    _put(hdr, H_FORCE, _f1(ctx[A_FORCE], n), n)
    cycles = dyn[D_CYCLES]
    hdr[H_CYCLES] = cycles
    hdr[H_OVERRUNS] = dyn[D_OVERRUNS]
    hdr[H_MISSED] = dyn[D_MISSED]
    hdr[H_RATE] = 1.0 / fpar[F_DT]
    hdr[H_T] = cycles * fpar[F_DT]
    if dyn[D_PROGRESS]:
        hdr[H_DONE] = timing[T_PROGRESS_DONE]
        hdr[H_TOTAL] = timing[T_PROGRESS_TOTAL]
    hdr[H_HEARTBEAT] = cycles
    _put(hdr, H_OFFSETS, _f1(ctx[A_OFFSETS], n), n)
    _estimates(ctx, fpar, hdr, H_THETA, H_SIGMA, H_THETA_U, H_THETA_LEN)
    nx = ctx[C_EXTRAS]
    if nx > 0:
        _put(_f1(ctx[A_STATUS_EXTRAS], nx), 0, _f1(ctx[A_EXTRAS], nx), nx)
    hdr[H_SEQ] += 1.0


_I1 = numba.types.Array(numba.types.int64, 1, "C")
_F1 = numba.types.Array(numba.types.float64, 1, "C")
_F2 = numba.types.Array(numba.types.float64, 2, "C")
SIGNATURES = {steady_control: (_I1, _F1, _I1), steady_publish: (_I1, _F1, _I1, _F1),
              load_sample: (_I1, numba.types.int64, numba.types.int64, _F1, _F1, _F1, _F2, _F2, _F1)}


def warm_up() -> None:
    """Compile (or load from the cache) the kernels the cycle calls for their one signature (not
    run: they need a context or a sample; the cycle runs them on live arrays only).
    ``arrowd.control.kernels``' own warm-up first: compiling these compiles their callees too,
    which must have their one signature, and no other, before."""
    K.warm_up()
    for kernel, sig in SIGNATURES.items():
        # compiled for this signature even where a caller compiled the kernel as its callee
        # already (steady_control compiles load_sample with its own argument types): the cycle's
        # Python calls take this one, and nothing compiles after this (a second warm-up finds
        # every signature there)
        if tuple(sig) not in [tuple(s) for s in kernel.signatures]:
            kernel.compile(sig)
        kernel.disable_compile()




def sample_source(traj) -> list[int] | None:
    """The address and three strides in bytes of each of ``traj``'s (q, qdot, qddot, Y, R, X),
    the 24 entries :func:`load_sample` reads; None when one is not float64 (no kernel reads it)."""
    arrays = (traj.q, traj.qdot, traj.qddot, traj.Y, traj.R, traj.X)
    if not all(a.dtype == np.float64 for a in arrays):
        return None
    return [x for a in arrays for x in (a.ctypes.data, *a.strides, 0, 0)[:4]]
