"""The cycle: one period of the robot's control, as a fixed sequence of phases (LinuxCNC's
``emcmotController`` style), read top to bottom in :meth:`Cycle.step`:

1. **read inputs**: SYNC, this cycle's feedback, joint positions (raw + homing offsets), velocity;
2. **check faults**: missing feedback, drive events (heartbeat, EMCY), overruns, drive states;
3. **take one request** (``arrowd.loop.requests``);
4. **advance the reference** (``arrowd.loop.reference``: hold, trajectory, homing, controlled stop);
5. **control**: the controller (eq. 24's projection and saturation inside it) and the safety
   checks on its command;
6. **write outputs**: forces and the drives' power request to the hardware;
7. **publish**: timing, status, telemetry (``arrowd.loop.publish``).

The pacer and the process around it live in ``arrowd.loop.process`` (real time) or in the caller
(lockstep tests).  Requests (``submit``) are answered in ``replies``; state changes, faults and
progress go to ``events``: deques read by the supervisor (or a test) between cycles.  The drives'
protocol (CiA 402 controlwords and statuswords) stays below the hardware line
(:class:`arrowd.hardware.Hardware`).
"""

from __future__ import annotations

import logging
from collections import deque
from time import perf_counter_ns

import numpy as np

from arrowd.control import CONTROLLERS, VelocityEstimator, make_controller
from arrowd.control.codes import OK
from arrowd.control.jit import warmed_kernels
from arrowd.hardware import DriveRequest, Hardware
from arrowd.homing import CoordinatedHoming, HomingError
from arrowd.homing_geometry import search_geometry
from arrowd.loop.messages import Event, Request
from arrowd.loop.motions import DriveMotions
from arrowd.loop.publish import Publisher
from arrowd.loop.reference import Advance, Reference
from arrowd.loop.requests import RequestHandlers
from arrowd.loop.shared import StatusBlock
from arrowd.loop.transitions import Transitions
from arrowd.safety import Fault, SafetyMonitor
from arrowd.states import DaemonState as S, EventTopic, FaultKind, ReferenceMode
from arrowd.telemetry.ring import drive_object_groups
from arrowd.trajectory.ring import ReferenceUnderrun

log = logging.getLogger(__name__)

#: the phases of :meth:`Cycle.step`, in order (``Cycle.phase_ns`` holds their boundaries)
PHASES = ("read_inputs", "check_faults", "request", "reference", "control", "write_outputs", "publish")

#: what a steady cycle compares, as module globals (a global's lookup is cheaper than a member's on
#: its class)
_INIT, _ENABLED, _HOMING, _NOTHING = S.INIT, DriveRequest.ENABLED, ReferenceMode.HOMING, Advance.NOTHING


class Cycle(DriveMotions, Transitions):
    """One robot's cycle: states, safety, homing, reference and controller.  The phases are
    here; the drives' enable and the motions are in :mod:`arrowd.loop.motions`, the states, events
    and faults in :mod:`arrowd.loop.transitions` (mixins of this one object).

    :param config: :class:`arrowd.config.Config`
    :param model: the robot model
    :param hardware: a :class:`arrowd.hardware.Hardware` (opened by :meth:`open`)
    :param status: shared status block (a local one when None)
    :param telemetry: optional :class:`arrowd.telemetry.TelemetryRing` (producer side); one row
        per cycle in the layout of :class:`arrowd.telemetry.TelemetryLayout`
    """

    def __init__(self, config, model, hardware: Hardware, *, status: StatusBlock | None = None,
                 telemetry=None):
        self.cfg = config
        self.model = model
        self.hw = hardware
        self.n = n = model.n_joints
        self.dt = dt = config.loop.period_s
        cc = config.control
        self.controllers = {name: make_controller(name, cc, dt, n) for name in CONTROLLERS}
        self.homing_controller = make_controller("pd", cc, dt, n)
        self.controller_name = cc.controller
        self.velocity = VelocityEstimator(dt, n, cc.velocity_cutoff_hz)
        lo, hi = config.robot.rail_travel_m
        self.safety = SafetyMonitor(config.safety, n, dt, lo, hi)
        homing = CoordinatedHoming(config.homing, config.robot.home_switch_m, dt,
                                   search_geometry(model, config.robot))
        self.reference = Reference(model, homing, dt, config.safety.stop_decel_m_s2)
        self.handlers = RequestHandlers(self)
        extra = drive_object_groups(config)          # the drives' extra TPDO objects, if any
        self.publisher = Publisher(status or StatusBlock(local=True, ring=1024,
                                                         extras=sum(len(c) for _, c in extra)),
                                   telemetry, n, config.loop.status_every, dt, extra)
        self.offsets = np.zeros(n)
        self.homed = False
        #: homing a homed robot: the move to X0 runs first, then the switch search (motions)
        self.search_after_move = False
        self.state = S.INIT
        self.fault: Fault | None = None
        self.requests: deque[Request] = deque()
        self.replies: deque = deque()
        self.events: deque[Event] = deque()
        self._next_id = 1
        self.force = np.zeros(n)
        self._zero = np.zeros(n)
        self._no_saturation = np.zeros(n, dtype=bool)
        self.q = np.zeros(n)
        self.qdot = np.zeros(n)
        #: the drives whose q the last cycle bridged (``kernels.joint_state`` updates it in place)
        self.was_bridged = np.zeros(n, dtype=bool)
        self.bridging = False                        #: the last cycle bridged a drive's q
        self.pose = np.array(model.home_pose, dtype=float)
        self.fb = None                  #: this cycle's feedback (the hardware's preallocated object)
        self.out = None                 #: this cycle's ControlOutput, None while not controlling
        self.cycles = 0
        self.overruns = 0
        self.missed_feedback = 0
        self._enable_deadline = 0       #: cycle by which the drives must be enabled; 0: not waiting
        self._then: ReferenceMode | None = None
        self._shut_down = False
        #: perf_counter_ns at the start of each phase of the last step, and at its end
        self.phase_ns = [0] * (len(PHASES) + 1)
        self._event = None              #: a drive event polled by a cycle found not steady
        #: homing's step taken by a cycle found not steady by it (it ended or failed): (mode before,
        #: Advance or None, exception or None) for the phases' reference phase
        self._advanced = None
        # imported here, not at the top: it imports the kernels (numba), whose cache directory is
        # configured before their first import (arrowd.control.jit)
        from arrowd.loop.steady import SteadyPath

        self._joint_state_kernel = warmed_kernels().joint_state
        self._velocity_arrays = self.velocity.kernel_arrays()
        #: the steady path (``arrowd.loop.steady``): its kernels, and its contexts for the phases'
        #: publish
        self.steady = SteadyPath(self)
        #: take the steady path where a cycle is steady; False (a test's) runs every cycle through
        #: the phases, which call the same kernels one by one
        self.take_steady_path = True
        #: plan the move to X0 that ends homing inside the cycle (in-process use); the cycle
        #: process sets False and the supervisor plans it
        self.plan_home_move_in_cycle = True

    # ------------------------------------------------------------------ public
    @property
    def status(self) -> StatusBlock:
        return self.publisher.status

    @property
    def telemetry(self):
        return self.publisher.telemetry

    @property
    def controller(self):
        return self.controllers[self.controller_name]

    @property
    def drive_request(self) -> DriveRequest:
        return self.hw.request

    def submit(self, method: str, **params) -> int:
        rid = self._next_id
        self._next_id += 1
        self.requests.append(Request(rid, method, params))
        return rid

    def open(self) -> None:
        self.hw.open()
        self.set_state(S.CONFIGURED)

    def shutdown(self) -> None:
        """Power the drives off and close the hardware (every exit path); safe to call twice."""
        if self._shut_down:
            return
        self._shut_down = True
        hw = self.hw
        try:
            hw.power_off()
            self.force.fill(0.0)
            for _ in range(3):
                hw.begin_cycle()
                hw.read(self.cfg.loop.feedback_wait_s)
                hw.write(self.force)
        except Exception:  # noqa: BLE001 - closing must go on
            log.exception("while disabling the drives at shutdown")
        finally:
            hw.close()

    # ------------------------------------------------------------------ the cycle
    def step(self, latency_s: float = 0.0, overran: int = 0) -> None:
        """One cycle.  ``overran``: the deadlines the last cycle ran past (the pacer skipped them),
        so this cycle starts ``1 + overran`` periods after the last: the reference and the
        velocity estimate follow the clock, not the count of cycles.

        A steady cycle (``arrowd.loop.steady``) runs the phases from the joint state to the checked
        command in one compiled call, with the same numbers; its ``check_faults``, ``request`` and
        ``reference`` phases are then the checks that it is steady, and ``control`` is that call."""
        ns = self.phase_ns
        ns[0] = perf_counter_ns()
        fb = self._read_feedback(overran)
        if self.take_steady_path and self._steady_step(fb, latency_s, overran):
            return
        self._joint_state(fb, overran)
        ns[1] = perf_counter_ns()
        fault = self._check_faults(fb, overran)
        if fault is not None:
            self.enter_fault(fault)
        ns[2] = perf_counter_ns()
        if self.requests:
            self.handlers.take_one()
        ns[3] = ns[4] = perf_counter_ns()
        try:
            if fault is None:
                self._advance_reference(fb, 1 + overran)
            else:
                self._advanced = None            # a fault's cycle: the phases do not advance either
            ns[4] = perf_counter_ns()
            fault = self._control(fb)
        except Exception as exc:  # noqa: BLE001 - any error in a cycle is a fault with its cause
            log.exception("exception in the cycle")
            fault = self.fault_of(FaultKind.CYCLE_EXCEPTION, f"{type(exc).__name__}: {exc}")
        if fault is not None:
            self.enter_fault(fault)
        ns[5] = perf_counter_ns()
        self._write_outputs()
        ns[6] = perf_counter_ns()
        self.publisher.publish(self, latency_s, (ns[6] - ns[0]) * 1e-9)
        ns[7] = perf_counter_ns()

    def _steady_step(self, fb, latency_s: float, overran: int) -> bool:
        """The rest of a steady cycle (see :meth:`step`); False, having changed nothing, when this
        cycle is not steady.  A cycle after an overrun is steady too (the reference and the
        velocity estimate ``1 + overran`` periods on, as in the phases) unless its overrun is the
        ``overruns`` fault, and so is a cycle with a TPDO missing or back (q bridged along the
        reference as :meth:`_joint_state` does) unless the missing one is the ``feedback_missing``
        fault (in homing the bridge follows last cycle's reference, copied before homing's step
        moves it): a late cycle must not be a slow one."""
        if (not fb.all_enabled or self.requests or self._enable_deadline or self.state is _INIT
                or self.hw.request is not _ENABLED):
            return False
        if overran and self.safety.overrun_limit_reached(overran):
            return False
        fresh = fb.all_fresh
        bridge = not fresh or self.bridging
        if not fresh and self.safety.feedback_limit_reached(fb.fresh):
            return False
        steady = self.steady
        ref = self.reference
        periods = 1 + overran
        if not steady.sample(ref, periods):
            return False
        homing = ref.mode is _HOMING
        if bridge:
            steady.bridge(ref)
        ev = self.hw.poll_events()
        if ev is not None:
            self._event = ev                 # the phases report it
            return False
        if homing:                           # its step, here: the phases go on if it ended or failed
            outcome = self._step_reference(fb, periods)
            if outcome[1] is not _NOTHING:
                self._advanced = outcome
                return False
        ns = self.phase_ns
        ns[1] = perf_counter_ns()
        self.safety.count_overrun(overran)
        ns[2] = ns[3] = ns[4] = perf_counter_ns()
        try:
            if homing:
                ctx = steady.homing_context(self.controller_name)
                code, i = steady.control(self, ctx)
                self.out = self.homing_controller.out
            else:
                ctx = steady.context(self.controller_name)
                code, i = steady.control(self, ctx)
                self.out = self.controller.out
            steady.cycles += 1
            if bridge:
                self._count_missing(fb)
            fault = None
            if code == steady.TORN:          # as Reference._load's check: the sample is not valid
                k = ref.k
                exc = ReferenceUnderrun(k, min(k // ref.traj.B, ref.traj.n_blocks - 1))
                self.enter_fault(self.fault_of(FaultKind.REFERENCE_UNDERRUN, str(exc), None,
                                               {"sample": exc.sample, "block": exc.block}))
                fault = self._control(fb)
            else:
                if steady.loads_sample:
                    ref.k += periods
                if code != OK:
                    fault = self.safety.describe(code, i, self.q, ref.q_d, ref.qdot_d, self.force, ref.R)
        except Exception as exc:  # noqa: BLE001 - as in the phases: a fault with its cause
            log.exception("exception in the cycle")
            fault = self.fault_of(FaultKind.CYCLE_EXCEPTION, f"{type(exc).__name__}: {exc}")
            ctx = None
        if fault is not None:
            self.enter_fault(fault)
        ns[5] = perf_counter_ns()
        self._write_outputs()
        ns[6] = perf_counter_ns()
        if ctx is None:
            self.publisher.publish(self, latency_s, (ns[6] - ns[0]) * 1e-9)
        else:
            steady.publish(self, ctx, (ns[6] - ns[0]) * 1e-9, latency_s)
        ns[7] = perf_counter_ns()
        return True

    # ------------------------------------------------------------------ phases
    def _read_feedback(self, overran: int):
        hw = self.hw
        hw.begin_cycle()
        fb = self.fb = hw.read(self.cfg.loop.feedback_wait_s)
        self.cycles += 1
        if overran:
            self.overruns += 1
        return fb

    def _joint_state(self, fb, overran: int) -> None:
        """q (raw + homing offsets; a missing TPDO bridged) and the velocity estimate: the kernel
        ``kernels.joint_state``, as on the steady path.

        A drive whose TPDO did not come (its position is the last one, not a measurement of now; a
        stale value would read as a stop, then a jump) keeps its q moved along the reference, the
        tracking error held (without a reference, drives off: the last q).  Extrapolating the
        velocity estimate instead would close the loop on a straight line: the controller would
        push against the phantom error that grows as the reference curves away from it, and a
        velocity spiked by the jump at a gap's end would carry on through the next gap.  A drive
        whose TPDO is back re-enters the velocity estimate at its measured position without a
        step.  Missing TPDOs are counted; N in a row are a fault (``safety``)."""
        periods = 1 + overran
        bridge = not fb.all_fresh or self.bridging
        ref = self.reference
        qdot_d, qddot_d, active = ref.qdot_d, ref.qddot_d, ref.active
        adv = self._advanced
        if bridge and adv is not None and adv[0] is _HOMING:   # the steady path took homing's step
            qdot_d, qddot_d = self.steady.homing_bridge  # already: last cycle's reference, copied before
            active = True
        va = self._velocity_arrays
        self._joint_state_kernel(fb.position_m, self.offsets, fb.fresh, bridge, active, self.dt, periods,
                                 self.q, self.qdot, self.was_bridged, qdot_d, qddot_d, va.q_prev, va.v,
                                 va.ist, va.inv_dt, va.alpha)
        if bridge:
            self._count_missing(fb)

    def _count_missing(self, fb) -> None:
        """After a bridged joint state: the TPDOs missing this cycle counted, and whether the next
        cycle bridges (a drive whose TPDO is back re-enters the velocity estimate then)."""
        missed = self.n - int(np.count_nonzero(fb.fresh))
        self.missed_feedback += missed
        self.bridging = missed > 0

    def _check_faults(self, fb, overran: bool) -> Fault | None:
        if self.state == S.INIT:
            return None
        fault = self.safety.count_feedback(fb.fresh)
        if fault is None:
            ev, self._event = self._event, None
            if ev is None:
                ev = self.hw.poll_events()
            if ev is not None:
                fault = Fault(ev.kind, ev.message, ev.drive, ev.values)
        over = self.safety.count_overrun(overran, self.hw.request is DriveRequest.ENABLED)
        if fault is None:
            fault = over
        if self.state == S.CONFIGURED and fb.all_fresh:
            self.set_state(S.DISABLED)
        if fault is None and self.hw.request is DriveRequest.ENABLED:
            fault = self._check_drives(fb)
        return fault

    def _step_reference(self, fb, periods: int) -> tuple:
        """The reference's advance: (mode before, :class:`Advance` or None, its exception or None)."""
        ref = self.reference
        was = ref.mode
        try:
            return was, ref.advance(fb.position_m, fb.home_switch, periods), None
        except Exception as exc:  # noqa: BLE001 - judged by _advance_reference, as if raised there
            return was, None, exc

    def _advance_reference(self, fb, periods: int) -> None:
        ref = self.reference
        outcome, self._advanced = self._advanced, None     # taken already by the steady path
        was, what, exc = outcome if outcome is not None else self._step_reference(fb, periods)
        if isinstance(exc, HomingError):
            self.enter_fault(self.fault_of(FaultKind.HOMING_FAILED, str(exc), exc.drive))
            return
        if isinstance(exc, ReferenceUnderrun):
            self.enter_fault(self.fault_of(FaultKind.REFERENCE_UNDERRUN, str(exc), None,
                                           {"sample": exc.sample, "block": exc.block}))
            return
        if exc is not None:
            raise exc                        # the cycle's exception fault (step)
        if what is Advance.REFERENCE_LATE:
            b = (ref.k - 1) // ref.traj.B + 1
            self.enter_fault(self.fault_of(FaultKind.REFERENCE_UNDERRUN, f"trajectory block {b} (from "
                                           f"sample {b * ref.traj.B}) was not prepared in time",
                                           None, {"sample": b * ref.traj.B, "block": b}))
        elif what is Advance.TRAJECTORY_DONE:
            self.pose[:] = ref.X_d
            self.emit(EventTopic.TRAJECTORY_DONE, {"stopped": was is ReferenceMode.STOPPING,
                                                   "row_index": self.publisher.row_index(self.cycles)})
            if self.state is S.HOMING and self.home_move_done(was is ReferenceMode.STOPPING):
                return                           # at X0: the switch search has begun
            if self.state in (S.RUNNING, S.HOMING):
                self.set_state(S.READY)
        elif what is Advance.HOMING_DONE:
            self._homing_finished()
        elif what is Advance.HOMING_ABORTED:
            self.hw.deactivate()
            self.set_state(S.DISABLED)

    def _control(self, fb) -> Fault | None:
        ref = self.reference
        if fb.all_enabled and ref.active and self.hw.request is DriveRequest.ENABLED:
            ctrl = self.homing_controller if ref.mode is ReferenceMode.HOMING else self.controller
            out = ctrl.step(self.q, self.qdot, ref.q_d, ref.qdot_d, ref.qddot_d, ref.Y_d, ref.R)
            np.copyto(self.force, out.force_n)
            self.out = out
            return self.safety.check(self.q, ref.q_d, ref.qdot_d, self.force, out.saturated, True, ref.R,
                                     not fb.all_fresh)
        self.force.fill(0.0)
        self.out = None
        return self.safety.check(self.q, self.q, self._zero, self.force, self._no_saturation, False)

    def _write_outputs(self) -> None:
        """Forces only while the drives are asked to be enabled.  A non-finite force never gets
        here unnoticed: the control phase's safety check latches ``non_finite`` (quick stop, so
        zero force), and the codec sends NaN as zero."""
        f = self.force
        if self.hw.request is not _ENABLED:
            f.fill(0.0)
        self.hw.write(f)
