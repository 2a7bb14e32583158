"""The steady cycle in two compiled calls (:mod:`arrowd.loop.cycle_kernels`): what most cycles of
a running robot do, without the Python between the phases.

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
once per controller from the arrays each object lends through its ``kernel_arrays()``, which are
never reallocated), a float64 array of parameters and a small int64 array the cycle sets each
cycle (the row, the block).
"""

from __future__ import annotations

import numpy as np

from arrowd.control.codes import KIND_L1, KIND_PD
from arrowd.loop.cycle_kernels import (  # the layouts of the context and the per-cycle arrays
    A_BRIDGE_QDDOTD,
    A_BRIDGE_QDOTD,
    A_COMPUTE_US,
    A_EST,
    A_EXTRAS,
    A_FILT,
    A_FORCE,
    A_FRESH,
    A_FST,
    A_G,
    A_GP,
    A_IPAR,
    A_IST,
    A_LATENCY_US,
    A_MISSING,
    A_OFFSETS,
    A_OUT,
    A_PAR,
    A_POS,
    A_POSE,
    A_Q,
    A_QD,
    A_QDDOTD,
    A_QDOT,
    A_QDOTD,
    A_R,
    A_RESC,
    A_RHAT,
    A_RING_K,
    A_RING_V,
    A_SAT,
    A_SATC,
    A_STATUS_EXTRAS,
    A_STATUS_HDR,
    A_TEL_DATA,
    A_TEL_HDR,
    A_TEL_SEQ,
    A_THETA,
    A_TPAR,
    A_VIST,
    A_VQPREV,
    A_VV,
    A_WAS_BRIDGED,
    A_XD,
    A_YD,
    C_EST_KIND,
    C_EXTRAS,
    C_FB_LIMIT,
    C_KIND,
    C_M,
    C_N,
    C_RES_LIMIT,
    C_RING,
    C_SAT_LIMIT,
    C_STATUS_RING,
    C_TEL,
    C_TEL_CAP,
    C_TEL_WIDTH,
    C_TIMING_COUNT,
    C_USE_R,
    D_ARRAYS,
    D_BLOCK,
    D_BRIDGE,
    D_CHECK_LIMITS,
    D_CONTROLLER,
    D_CYCLES,
    D_HEADER,
    D_HOMED,
    D_LOAD,
    D_MISSED,
    D_OUT,
    D_OVERRUNS,
    D_PERIODS,
    D_POSE_XD,
    D_PROGRESS,
    D_ROW,
    D_SLOT,
    D_STATE,
    D_TAGS,
    F_ALPHA,
    F_BASE,
    F_DT,
    F_HIGH,
    F_INV_DT,
    F_KD,
    F_KP,
    F_LIM,
    F_LOW,
    F_PER_SPEED,
    F_R_GAIN,
    F_RESIDUAL,
    F_UNIT,
    G_AD,
    G_COMPUTE,
    G_CYCLE,
    G_EST,
    G_EST_LEN,
    G_EXTRAS,
    G_F,
    G_FB,
    G_FF,
    G_LATENCY,
    G_Q,
    G_QD,
    G_SIGMA_HAT,
    G_T,
    G_THETA_HAT,
    G_XD,
    N_CTX,
    N_DYN,
    N_FPAR,
    N_TIMING,
    T_COMPUTE_US,
    T_LATENCY_US,
    T_PROGRESS_DONE,
    T_PROGRESS_TOTAL,
    TORN,
    sample_source,
    steady_control,
    steady_publish,
    warm_up,
)
from arrowd.loop.publish import POSE_IS_REFERENCE, header_progress
from arrowd.loop.shared import LAYOUT
from arrowd.states import ReferenceMode
from arrowd.telemetry.ring import DRIVE_OBJECTS

_HOLD, _TRAJECTORY, _HOMING = ReferenceMode.HOLD, ReferenceMode.TRAJECTORY, ReferenceMode.HOMING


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
        # the drives' extra TPDO objects (the codec's array), into the row and the status block
        extras = getattr(fb, "extras", None)
        nx = pub.n_extras
        if nx:
            if extras is None or extras.size < nx or st.extras.size < nx:
                raise ValueError(f"{nx} extra TPDO objects configured, but the feedback or the status "
                                 "block holds fewer")
            ctx[C_EXTRAS] = nx
            put(A_EXTRAS, extras)
            put(A_STATUS_EXTRAS, st.extras)
        tel = pub.telemetry
        if tel is not None:
            hdr, seq, data = tel.kernel_arrays()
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
            if nx:
                ctx[G_EXTRAS] = groups[DRIVE_OBJECTS].start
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
        warm_up()               # the steady kernels (and the controllers' they call) compiled now
        self.cyc = cyc
        self._contexts: dict[str, SteadyContext] = {}
        self.dyn = np.zeros(N_DYN, dtype=np.int64)
        self.timing = np.zeros(N_TIMING)
        self._controlled = None         # dyn[D_OUT] as last written
        self._traj = None               # the trajectory whose rows the dyn addresses point into
        self._block = -2
        self._tags = self._located = None   # a ring's (RingTrajectory.kernel_arrays)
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
        if traj.streamed:
            views, self._tags, self._located = traj.kernel_arrays()
        else:
            views, self._tags, self._located = [traj], None, None
        rows = []
        for v in views:
            src = sample_source(v)
            if src is None:
                return False
            rows.append(src)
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
            if b != self._located[0] or b >= traj.n_blocks or self._tags[slot] != b:
                return False        # a new block (locate reports lateness) or a missing one
            if b != self._block:
                dyn[D_ARRAYS:] = self._rows[slot]
                dyn[D_BLOCK], dyn[D_SLOT] = b, slot
                dyn[D_TAGS] = self._tags.ctypes.data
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
        if controlled is not self._controlled:       # written when it changes only
            dyn[D_OUT] = self._controlled = controlled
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
