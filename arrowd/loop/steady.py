"""The steady cycle in two compiled calls: what most cycles of a running robot do, without the
Python between the phases.

A cycle is *steady* when nothing but the numbers changes: the drives are enabled and asked to be,
no request and no drive event is waiting, and the reference holds a pose, follows a trajectory
inside the block it is already in, or homes (the homing's step, in Python, ran first and did not end
or fail: the homing controller's context, the configured controller's estimates in the telemetry
row).  A cycle after an overrun (``D_PERIODS``) and one with a TPDO missing or back (``D_BRIDGE``:
q bridged by ``kernels.joint_state`` as in the phases; in homing along last cycle's reference, copied before
homing's step moves it) are steady too, unless that overrun or missing TPDO is the fault
(``Cycle._steady_step``).  Then
:meth:`Cycle.step <arrowd.loop.cycle.Cycle.step>` runs, after the hardware's read:

- :func:`steady_control`: joint positions (raw + homing offsets, or bridged), the velocity estimate, the
  feedback counters, the trajectory's sample copied into the reference buffers (its ring slot's tag
  checked before and after the copy, as ``RingTrajectory.locate`` and ``check`` do), the
  controller (PD or L1 / extended L1 / with friction: the same kernels as
  ``arrowd.control.kernels``) and the safety checks on its command;
- the hardware's write, as in any cycle;
- :func:`steady_publish`: the timing rings of the status block, the telemetry row and, every
  ``status_every`` cycles, the status header.

Every other cycle (a state change, a request, a fault, a new block, the homing's end, the
controlled stop)
takes the phases of ``Cycle.step`` one by one, and the two give the same numbers: the kernels are
the same, compiled without fast-math (``tests/test_steady.py`` holds a run both ways bit for bit).

The kernels take one int64 *context* of array addresses and sizes (:class:`SteadyContext`, built
once per controller from the arrays the objects own, which are never reallocated), a float64
array of parameters and a small int64 array the cycle sets each cycle (the row, the block): a
numba call costs about 40 ns per argument, so three arguments instead of sixty.
"""

from __future__ import annotations

import numba
import numpy as np

from arrowd.control import kernels as K
from arrowd.control.codes import KIND_L1, KIND_PD
from arrowd.loop.shared import HEADER, LAYOUT
from arrowd.loop.publish import POSE_IS_REFERENCE, header_progress
from arrowd.states import ReferenceMode
from drivers.syscalls import address_pointer as _ptr

_HOLD, _TRAJECTORY, _HOMING = ReferenceMode.HOLD, ReferenceMode.TRAJECTORY, ReferenceMode.HOMING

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
 N_CTX) = range(73)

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
def _at(dyn, a, j, i, c):
    """Element [j, i, c] of the sample's array ``a`` (0 q ... 5 X) through its strides."""
    d = D_ARRAYS + 4 * a
    return numba.carray(_ptr(dyn[d] + j * dyn[d + 1] + i * dyn[d + 2] + c * dyn[d + 3]), (1,), np.float64)[0]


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
        qddot_d = _f1(ctx[A_QDDOTD], n)
        X_d = _f1(ctx[A_XD], 4)
        j = dyn[D_ROW]
        for i in range(n):
            q_d[i] = _at(dyn, 0, j, i, 0)
            qdot_d[i] = _at(dyn, 1, j, i, 0)
            qddot_d[i] = _at(dyn, 2, j, i, 0)
            for c in range(4):
                Y_d[i, c] = _at(dyn, 3, j, i, c)
            for c in range(n):
                R[i, c] = _at(dyn, 4, j, i, c)
        for c in range(4):
            X_d[c] = _at(dyn, 5, j, c, 0)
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
    do: time, q, q_d, force, the command's parts, X_d, the estimates, timing, cycle."""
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
    row[ctx[G_COMPUTE]] = timing[T_COMPUTE_US]
    row[ctx[G_LATENCY]] = timing[T_LATENCY_US]
    row[ctx[G_CYCLE]] = cycles
    seq[s] = np.uint64(2) * w + np.uint64(2)
    th[0] = w + np.uint64(1)


@_jit
def _header(ctx, fpar, dyn, timing, hdr):
    """The status header (``arrowd.loop.shared.LAYOUT``), under the status block's sequence lock."""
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
    hdr[H_SEQ] += 1.0


_I1 = numba.types.Array(numba.types.int64, 1, "C")
_F1 = numba.types.Array(numba.types.float64, 1, "C")
SIGNATURES = {steady_control: (_I1, _F1, _I1), steady_publish: (_I1, _F1, _I1, _F1)}


def warm_up() -> None:
    """Compile (or load from the cache) both kernels for their one signature (not run: they need
    a context; :class:`SteadyPath` runs them on live arrays only)."""
    for kernel, sig in SIGNATURES.items():
        if not kernel.signatures:
            kernel.compile(sig)
            kernel.disable_compile()


# ---------------------------------------------------------------------- the cycle's side
def _addr(a: np.ndarray) -> int:
    if not a.flags.c_contiguous:
        raise ValueError("the steady path needs C-contiguous arrays")
    return a.ctypes.data


class SteadyContext:
    """The context of one controller: every array's address, with the arrays held (so the
    addresses stay valid).  Built from the cycle's objects, which never reallocate them.

    ``estimates``: the controller whose estimates the telemetry row shows, when not ``controller``
    itself (homing: the PD homing controller commands, the configured controller's estimates are
    shown, as ``Publisher._row`` does); only a PD controller's context may show another's.
    ``bridge_along``: the (qdot_d, qddot_d) a bridged q follows, when not the reference's own
    arrays (homing: its step moves them before the control, so the cycle copies last cycle's
    there first, :meth:`SteadyPath.bridge`)."""

    def __init__(self, cyc, controller, estimates=None, bridge_along=None):
        n = cyc.n
        ctx = np.zeros(N_CTX, dtype=np.int64)
        fpar = np.zeros(N_FPAR)
        keep = []

        def put(slot: int, a: np.ndarray) -> None:
            keep.append((slot, a))
            ctx[slot] = _addr(a)

        fb, ref = cyc.fb, cyc.reference          # fb: the hardware's, overwritten in place
        vel, saf = cyc.velocity.kernel_arrays(), cyc.safety.kernel_arrays()
        ctx[C_N] = n
        ctx[C_FB_LIMIT] = saf.feedback_missing_cycles
        ctx[C_SAT_LIMIT] = saf.sat_limit_cycles
        fpar[F_LOW], fpar[F_HIGH] = saf.low, saf.high
        fpar[F_BASE], fpar[F_PER_SPEED] = saf.following_error_m, saf.following_error_per_speed_s
        fpar[F_RESIDUAL] = saf.encoder_residual_m
        ctx[C_RES_LIMIT] = saf.encoder_residual_cycles
        fpar[F_INV_DT], fpar[F_ALPHA], fpar[F_DT] = vel.inv_dt, vel.alpha, cyc.dt
        c = controller.kernel_arrays()
        e = c if estimates is None else estimates.kernel_arrays()
        for slot, a in ((A_POS, fb.position_m), (A_FRESH, fb.fresh), (A_OFFSETS, cyc.offsets), (A_Q, cyc.q),
                        (A_QDOT, cyc.qdot), (A_VQPREV, vel.q_prev), (A_VV, vel.v), (A_VIST, vel.ist),
                        (A_MISSING, saf.missing_cycles), (A_QD, ref.q_d), (A_QDOTD, ref.qdot_d),
                        (A_QDDOTD, ref.qddot_d), (A_YD, ref.Y_d), (A_R, ref.R), (A_XD, ref.X_d),
                        (A_SATC, saf.sat_cycles), (A_RESC, saf.residual_cycles), (A_FORCE, cyc.force),
                        (A_WAS_BRIDGED, cyc.was_bridged), (A_POSE, cyc.pose),
                        (A_BRIDGE_QDOTD, ref.qdot_d if bridge_along is None else bridge_along[0]),
                        (A_BRIDGE_QDDOTD, ref.qddot_d if bridge_along is None else bridge_along[1]),
                        (A_OUT, c.out), (A_SAT, c.saturated), (A_G, c.scratch)):
            put(slot, a)
        if estimates is not None and c.kind != KIND_PD:
            raise ValueError("only a PD controller's context shows another controller's estimates")
        if e.unit_n != c.unit_n:
            raise ValueError(f"the estimates' unit {e.unit_n} N differs from the controller's {c.unit_n} N")
        ctx[C_USE_R] = int(c.projection)
        fpar[F_UNIT], fpar[F_LIM] = c.unit_n, c.force_limit_n
        ctx[C_KIND] = c.kind
        if c.kind == KIND_L1:                   # L1 and the extended controllers
            ctx[C_RING] = c.ring_k.size
            for slot, a in ((A_PAR, c.par), (A_IPAR, c.ipar), (A_GP, c.gp), (A_IST, c.ist),
                            (A_FST, c.fst), (A_RING_K, c.ring_k), (A_RING_V, c.ring_v),
                            (A_RHAT, c.r_hat), (A_FILT, c.filt), (A_TPAR, c.tpar)):
                put(slot, a)
        else:
            fpar[F_KP], fpar[F_KD], fpar[F_R_GAIN] = c.pd_gains
        # the estimates (A_EST, A_THETA: the L1 step's own state when e is c)
        ctx[C_EST_KIND] = e.kind
        if e.kind == KIND_L1:
            ctx[C_M] = e.n_theta                # plain L1: no Theta_hat
            put(A_EST, e.est)
            put(A_THETA, e.theta)
        else:
            put(A_THETA, np.zeros(1))
        pub = cyc.publisher
        st = pub.status
        ctx[C_STATUS_RING] = st.ring
        ctx[C_TIMING_COUNT] = LAYOUT["timing_count"][0]
        put(A_STATUS_HDR, st.header)
        put(A_COMPUTE_US, st.compute_us)
        put(A_LATENCY_US, st.latency_us)
        tel = pub.telemetry
        if tel is not None:
            hdr, seq, data = tel.producer_arrays()
            ctx[C_TEL], ctx[C_TEL_CAP], ctx[C_TEL_WIDTH] = 1, tel.capacity, tel.width
            put(A_TEL_HDR, hdr)
            put(A_TEL_SEQ, seq)
            put(A_TEL_DATA, data)
            groups = pub.layout.groups
            for slot, g in ((G_T, "t"), (G_Q, "q"), (G_QD, "qd"), (G_F, "f"), (G_FB, "fb"), (G_AD, "ad"),
                            (G_FF, "ff"), (G_XD, "xd"), (G_THETA_HAT, "theta_hat"),
                            (G_SIGMA_HAT, "sigma_hat"), (G_EST, "est"), (G_COMPUTE, "compute_us"),
                            (G_LATENCY, "latency_us"), (G_CYCLE, "cycle")):
                ctx[slot] = groups[g].start
            ctx[G_EST_LEN] = groups["est"].stop - groups["est"].start
            if ctx[C_M] > ctx[G_EST_LEN]:
                raise ValueError("the telemetry row has fewer estimate columns than the controller")
        self.ctx, self.fpar, self._keep = ctx, fpar, keep

    def stale(self) -> list[int]:
        """Context slots whose array is no longer at its address (a test's check: none ever is)."""
        return [slot for slot, a in self._keep if a.ctypes.data != int(self.ctx[slot])]


class SteadyPath:
    """The cycle's steady path (see the module's text): :meth:`control` and :meth:`publish`.

    ``Cycle.steady`` holds one; a test sets it None to run every cycle through the phases.
    """

    def __init__(self, cyc):
        from arrowd.control import jit

        jit.warm_up()
        warm_up()
        self.cyc = cyc
        self._contexts: dict[str, SteadyContext] = {}
        self.dyn = np.zeros(N_DYN, dtype=np.int64)
        self.timing = np.zeros(N_TIMING)
        self._traj = None               # the trajectory whose rows the dyn addresses point into
        self._block = -2
        self._rows: list = []           # per slot: (addresses of q, qdot, qddot, Y, R, X, row strides)
        self.cycles = 0                 #: cycles that took the steady path
        #: last cycle's qdot_d and qddot_d, which a bridged q follows in homing (its step runs first)
        self._homing_bridge = np.zeros((2, cyc.n))

    TORN = TORN

    @property
    def loads_sample(self) -> bool:
        """This cycle's :meth:`sample` loads a trajectory's sample (False: a hold)."""
        return bool(self.dyn[D_LOAD])

    def context(self, name: str) -> SteadyContext:
        c = self._contexts.get(name)
        if c is None:
            c = self._contexts[name] = SteadyContext(self.cyc, self.cyc.controllers[name])
        return c

    def homing_context(self, name: str) -> SteadyContext:
        """The homing controller's context, the estimates of controller ``name`` in the rows."""
        key = "homing/" + name
        c = self._contexts.get(key)
        if c is None:
            cyc = self.cyc
            c = self._contexts[key] = SteadyContext(cyc, cyc.homing_controller, cyc.controllers[name],
                                                    bridge_along=tuple(self._homing_bridge))
        return c

    # ------------------------------------------------------------------ the reference's part
    def _trajectory_rows(self, traj) -> bool:
        """Per slot (one for a whole trajectory) the address and strides of each of its arrays;
        False when one is not float64 (that trajectory takes the phases)."""
        views = traj._views if traj.streamed else [traj]
        rows = []
        for v in views:
            arrays = (v.q, v.qdot, v.qddot, v.Y, v.R, v.X)
            if not all(a.dtype == np.float64 for a in arrays):
                return False
            rows.append([x for a in arrays for x in (a.ctypes.data, *a.strides, 0, 0)[:4]])
        self._rows = rows
        self._traj = traj
        self._block = -2
        return True

    def sample(self, ref, periods: int = 1) -> bool:
        """Set the dyn entries for this cycle's reference, ``periods`` periods after the last
        cycle: a trajectory's sample of now (``Reference.advance``: the samples whose time passed
        during an overrun are skipped) inside the block the cycle is in, or the reference's own
        buffers (a hold; homing, which the cycle advances itself before the control); False when
        the phases must run it."""
        mode = ref.mode
        dyn = self.dyn
        dyn[D_PERIODS] = periods
        dyn[D_BRIDGE] = 0
        if mode is _HOLD or mode is _HOMING:
            dyn[D_LOAD] = 0
            return True
        if mode is not _TRAJECTORY or ref.preloaded:
            return False
        traj = ref.traj
        k = ref.k + periods - 1
        if traj is not self._traj and not self._trajectory_rows(traj):
            return False
        if traj.streamed:
            if k >= traj.N:
                return False
            b = k // traj.B
            slot = b % traj.S
            if b != traj._block or b >= traj.n_blocks or traj.tags[slot] != b:
                return False        # a new block (locate reports lateness) or a missing one
            if b != self._block:
                dyn[D_ARRAYS:] = self._rows[slot]
                dyn[D_BLOCK], dyn[D_SLOT] = b, slot
                dyn[D_TAGS] = traj.tags.ctypes.data
                self._block = b
            dyn[D_ROW] = k - b * traj.B
        else:
            if k >= len(traj):
                return False
            if self._block != -1:
                dyn[D_ARRAYS:] = self._rows[0]
                dyn[D_BLOCK] = -1
                self._block = -1
            dyn[D_ROW] = k
        dyn[D_LOAD] = 1
        return True

    @property
    def homing_bridge(self) -> tuple[np.ndarray, np.ndarray]:
        """The (qdot_d, qddot_d) :meth:`bridge` copied in homing (``Cycle._joint_state`` follows them
        when this path took homing's step and then handed the cycle to the phases)."""
        return self._homing_bridge[0], self._homing_bridge[1]

    def bridge(self, ref) -> None:
        """This cycle's q is bridged (after :meth:`sample`: a TPDO is missing or came back),
        along ``ref``'s qdot_d and qddot_d as they are now, before homing's step moves them."""
        self.dyn[D_BRIDGE] = 1
        if ref.mode is _HOMING:
            hb = self._homing_bridge
            np.copyto(hb[0], ref.qdot_d)
            np.copyto(hb[1], ref.qddot_d)

    # ------------------------------------------------------------------ the cycle's part
    def control(self, cyc, ctx: SteadyContext) -> tuple[int, int]:
        """:func:`steady_control` on this cycle (after :meth:`sample`): (code, 0-based drive)."""
        dyn = self.dyn
        dyn[D_CHECK_LIMITS] = cyc.safety.check_limits
        return steady_control(ctx.ctx, ctx.fpar, dyn)

    def publish(self, cyc, ctx: SteadyContext, compute_s: float, latency_s: float,
                controlled: bool = True) -> None:
        """:func:`steady_publish` on this cycle (the phases' publish too): the timing, the row
        (``controlled`` False: the command's parts zero) and the status header when due (every
        ``status_every`` cycles and in any cycle with an event)."""
        t, dyn = self.timing, self.dyn
        t[T_COMPUTE_US] = compute_s * 1e6
        t[T_LATENCY_US] = latency_s * 1e6
        cycles = dyn[D_CYCLES] = cyc.cycles
        dyn[D_OUT] = controlled
        pub = cyc.publisher
        due = not cycles % pub.status_every or bool(cyc.events)
        dyn[D_HEADER] = due
        if due:                          # the header's values the kernel cannot read
            ref = cyc.reference
            mode = ref.mode
            dyn[D_STATE] = pub.state_index[cyc.state]
            dyn[D_HOMED] = cyc.homed
            dyn[D_CONTROLLER] = pub.controller_index[cyc.controller_name]
            dyn[D_OVERRUNS], dyn[D_MISSED] = cyc.overruns, cyc.missed_feedback
            dyn[D_POSE_XD] = mode in POSE_IS_REFERENCE
            progress = header_progress(ref)
            dyn[D_PROGRESS] = progress is not None
            if progress is not None:
                t[T_PROGRESS_DONE], t[T_PROGRESS_TOTAL] = progress
        steady_publish(ctx.ctx, ctx.fpar, dyn, t)
