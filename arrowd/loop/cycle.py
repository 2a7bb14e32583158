"""The cycle: SYNC, feedback, safety, controller, projection, saturation, commands (ARCHITECTURE.md).

``Cycle.step()`` runs one period; the pacer and the process around it live in ``arrowd.loop.process``
(real time) or in the caller (lockstep tests).  Requests (``submit``) are taken at the top of a cycle
and answered in ``replies``; state changes, faults and progress go to ``events``.  Both are deques
read by the supervisor (or a test) between cycles.

Reference sources, one active at a time:
``hold`` (a fixed pose, with its regressor and projector computed once), ``traj`` (a precomputed
:class:`JointTrajectory`), ``homing`` (joint-space synchronous translation, see ``arrowd.homing``).
A controlled stop is a short trajectory planned from the current reference to rest.
"""

from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np

from arrowd.control import make_controller
from arrowd.control.filters import VelocityEstimator
from arrowd.errors import KinematicsError, TrajectoryError
from arrowd.hardware import Hardware
from arrowd.homing import CoordinatedHoming, HomingError
from arrowd.loop.shared import CONTROLLER_NAMES, STATES, StatusBlock
from arrowd.safety import Fault, SafetyMonitor
from arrowd.telemetry import TelemetryLayout
from drivers.cia402 import (CW_DISABLE_VOLTAGE, CW_FAULT_RESET, CW_SHUTDOWN, State, decode_statusword,
                            transition)

log = logging.getLogger(__name__)

def drive_state(sw: int) -> str:
    """The CiA 402 state a statusword reports, by name."""
    return str(decode_statusword(sw))


def _controlword_table(target: State | None) -> tuple[int, ...]:
    """Controlword toward ``target`` for every value of statusword & 0x7F (drivers.cia402's
    transition; built once, indexed in the cycle).  A drive in FAULT stays there (disable voltage)
    until ``reset``, whose table (``target`` None) sends the fault-reset edge to faulted drives."""
    out = []
    for v in range(0x80):
        state = decode_statusword(v)
        if target is None:
            out.append(CW_FAULT_RESET if state is State.FAULT else CW_SHUTDOWN)
        elif state is State.FAULT:
            out.append(CW_DISABLE_VOLTAGE)
        else:
            out.append(transition(state, target))
    return tuple(out)


#: Cycle.drive_target -> controlword per statusword & 0x7F
CONTROLWORDS = {
    "disabled": _controlword_table(State.READY_TO_SWITCH_ON),
    "enabled": _controlword_table(State.OPERATION_ENABLED),
    "quick_stop": _controlword_table(State.QUICK_STOP_ACTIVE),
    "fault_reset": _controlword_table(None),
}


class Cycle:
    """One robot's cycle: states, safety, homing, reference and controller.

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
        self.status = status or StatusBlock(local=True, ring=1024)
        self.telemetry = telemetry
        cc = config.control
        self.controllers = {name: make_controller(name, cc, dt, n) for name in CONTROLLER_NAMES}
        self.homing_controller = make_controller("pd", cc, dt, n)
        self.controller_name = cc.controller
        self.velocity = VelocityEstimator(dt, n)
        lo, hi = config.robot.rail_travel_m
        self.safety = SafetyMonitor(config.safety, n, dt, lo, hi)
        self.homing = CoordinatedHoming(config.homing, config.robot.home_switch_m, dt)
        self.offsets = np.zeros(n)
        self.homed = False
        self.state = "init"
        self.fault: Fault | None = None
        self.requests: deque = deque()
        self.replies: deque = deque()
        self.events: deque = deque()
        self._next_id = 1
        # reference buffers
        self.mode = "none"             #: none | hold | traj | homing
        self.q_d = np.zeros(n)
        self.qdot_d = np.zeros(n)
        self.qddot_d = np.zeros(n)
        self.Y_d = np.zeros((n, 4))
        self.R = np.eye(n)
        self.X_d = np.array(model.home_pose, dtype=float)
        self.traj = None
        self.traj_k = 0
        self._loaded_this_cycle = False
        self.traj_stopping = False
        # drive targets
        self.drive_target = "disabled"   #: disabled | enabled | quick_stop
        self.controlword = np.full(n, CW_SHUTDOWN, dtype=np.uint16)
        self.force = np.zeros(n)
        self.zero = np.zeros(n)
        self._no_saturation = np.zeros(n, dtype=bool)
        self.q = np.zeros(n)
        self._shut_down = False
        self.fb = None                  #: this cycle's feedback (the hardware's preallocated object)
        self.qdot = np.zeros(n)
        self.cycles = 0
        self.overruns = 0
        self.missed_feedback = 0
        self._enable_deadline = 0
        self._pending_enable_then = None
        self.pose = np.array(model.home_pose, dtype=float)
        self.out = None
        self.layout = TelemetryLayout(n)
        self._progress_total = 0
        #: plan the move to X0 that ends homing inside the cycle (in-process use); the cycle
        #: process sets False and the supervisor plans it
        self.plan_home_move_in_cycle = True

    # ------------------------------------------------------------------ public
    @property
    def controller(self):
        return self.controllers[self.controller_name]

    def submit(self, method: str, **params) -> int:
        rid = self._next_id
        self._next_id += 1
        self.requests.append((rid, method, params))
        return rid

    def open(self) -> None:
        self.hw.open()
        self._set_state("configured")

    def shutdown(self) -> None:
        """Disable the drives and close the hardware (every exit path); safe to call twice."""
        if self._shut_down:
            return
        self._shut_down = True
        try:
            self.controlword.fill(CW_DISABLE_VOLTAGE)
            self.force.fill(0.0)
            for _ in range(3):
                self.hw.begin_cycle()
                self.hw.read(self.cfg.loop.feedback_timeout_s)
                self.hw.write(self.controlword, self.force)
        except Exception:  # noqa: BLE001 - closing must go on
            log.exception("while disabling the drives at shutdown")
        finally:
            self.hw.close()

    # ------------------------------------------------------------------ the cycle
    def step(self, latency_s: float = 0.0, overran: bool = False) -> None:
        t0 = time.perf_counter()
        hw = self.hw
        hw.begin_cycle()
        fb = self.fb = hw.read(self.cfg.loop.feedback_timeout_s)
        self.cycles += 1
        if overran:
            self.overruns += 1
        if not fb.fresh.all():
            self.missed_feedback += int(self.n - np.count_nonzero(fb.fresh))
        np.add(fb.position_m, self.offsets, out=self.q)
        self.qdot[:] = self.velocity.update(self.q)
        if self.requests:
            self._take_request()
        fault = None
        if self.state != "init":
            fault = self.safety.count_feedback(fb.fresh)
            if fault is None:
                fault = self._check_events()
            if fault is None and overran:
                fault = self.safety.count_overrun(True)
            elif fault is None:
                self.safety.count_overrun(False)
        if self.state == "configured" and fb.fresh.all():
            self._set_state("disabled")
        enabled = self._drives_enabled(fb.statusword)
        if fault is None and self.drive_target == "enabled":
            fault = self._check_drive_states(fb.statusword, enabled)
        try:
            if fault is None:
                self._update_reference(fb)
            if enabled and self.mode != "none" and self.drive_target == "enabled":
                ctrl = self.homing_controller if self.mode == "homing" else self.controller
                out = ctrl.step(self.q, self.qdot, self.q_d, self.qdot_d, self.qddot_d, self.Y_d, self.R)
                np.copyto(self.force, out.force_n)
                self.out = out
                if fault is None:
                    fault = self.safety.check(self.q, self.q_d, self.qdot_d, self.force, out.saturated, True)
            else:
                self.force.fill(0.0)
                self.out = None
                if fault is None:
                    fault = self.safety.check(self.q, self.q, self.zero, self.force,
                                              self._no_saturation, False)
        except Exception as exc:  # noqa: BLE001 - any error in a cycle is a fault with its cause
            log.exception("exception in the cycle")
            fault = Fault("cycle_exception", f"{type(exc).__name__}: {exc}")
            self.force.fill(0.0)
        if fault is not None:
            self._enter_fault(fault)
        if self.drive_target != "enabled" or not np.isfinite(self.force).all():
            self.force.fill(0.0)
        self._controlwords(fb.statusword)
        hw.write(self.controlword, self.force)
        compute = time.perf_counter() - t0
        self._publish(latency_s, compute)

    # ------------------------------------------------------------------ drives
    def _drives_enabled(self, sw: np.ndarray) -> bool:
        for s in sw.tolist():          # six Python ints: cheaper than three numpy temporaries
            if s & 0x6F != 0x27:
                return False
        return True

    def _check_drive_states(self, sw: np.ndarray, enabled: bool) -> Fault | None:
        if enabled and not self._enable_deadline:
            return None                # every drive in OPERATION ENABLED: none in FAULT, nothing to do
        faulted = (sw & 0x4F) == 0x08
        if faulted.any() and self.state not in ("fault", "estop"):
            i = int(np.argmax(faulted))
            return Fault("drive_fault", f"drive {i + 1}: statusword 0x{int(sw[i]):04x} reports FAULT",
                         i + 1, {"statusword": int(sw[i])})
        if not enabled and self.mode != "none" and self._enable_deadline == 0:
            # was enabled, one dropped out
            i = int(np.argmax((sw & 0x6F) != 0x27))
            return Fault("drive_fault", f"drive {i + 1} left OPERATION ENABLED (now "
                         f"{drive_state(int(sw[i]))}, statusword 0x{int(sw[i]):04x})", i + 1,
                         {"statusword": int(sw[i])})
        if not enabled and self._enable_deadline and self.cycles > self._enable_deadline:
            i = int(np.argmax((sw & 0x6F) != 0x27))
            return Fault("drive_fault", f"drive {i + 1} did not reach OPERATION ENABLED: stuck in "
                         f"{drive_state(int(sw[i]))} (statusword 0x{int(sw[i]):04x})", i + 1,
                         {"statusword": int(sw[i])})
        if enabled and self._enable_deadline:
            self._enable_deadline = 0
            self._on_enabled()
        return None

    def _controlwords(self, sw: np.ndarray) -> None:
        cw = self.controlword
        table = CONTROLWORDS[self.drive_target]
        faulted = False
        for i, s in enumerate(sw.tolist()):
            cw[i] = table[s & 0x7F]
            faulted |= s & 0x4F == 0x08
        if self.drive_target == "fault_reset" and not faulted:
            self.drive_target = "disabled"

    def _check_events(self) -> Fault | None:
        ev = self.hw.poll_events()
        if ev is None:
            return None
        return Fault(ev.kind, ev.message, ev.drive, ev.values)

    def _enable(self, then: str) -> None:
        """Ask the drives for OPERATION ENABLED; ``then`` (hold | homing) once they are."""
        self.drive_target = "enabled"
        self._pending_enable_then = then
        self._enable_deadline = self.cycles + max(10, int(1.0 / self.dt))
        self.mode = "none"

    def _on_enabled(self) -> None:
        then = self._pending_enable_then
        self._pending_enable_then = None
        self.velocity.reset(self.q)
        if then == "homing":
            self.homing.start(self.fb.position_m, self.fb.home_switch)
            self.q_d[:] = self.homing.q_d
            self.qdot_d.fill(0.0)
            self.qddot_d.fill(0.0)
            self.Y_d.fill(0.0)
            self.R[:] = np.eye(self.n)
            self.homing_controller.reset(self.q, self.qdot)
            self.mode = "homing"
        else:
            self._hold_here()
            self._set_state("ready")

    # ------------------------------------------------------------------ reference
    def _hold_pose(self, X: np.ndarray) -> None:
        self.X_d[:] = X
        self.q_d[:] = self.model.inverse_kinematics(X)
        self.qdot_d.fill(0.0)
        self.qddot_d.fill(0.0)
        self.Y_d[:] = self.model.regressor(X, np.zeros(4), np.zeros(4))
        self.R[:] = self.model.projector(X)
        self.mode = "hold"

    def _hold_here(self) -> None:
        X = self.model.forward_kinematics(self.q, guess=self.pose)
        self.pose[:] = X
        self.controller.reset(self.q, self.qdot)
        self._hold_pose(X)

    def _update_reference(self, fb) -> None:
        if self.mode == "traj":
            if self._loaded_this_cycle:
                self._loaded_this_cycle = False    # started (or a stop planned) in this cycle
            elif self.traj_stopping:
                self._load_stop_sample()
            elif self.traj_k < len(self.traj):
                self._load_sample()
            else:
                self._trajectory_finished()
        elif self.mode == "homing":
            h = self.homing
            try:
                h.step(fb.position_m, fb.home_switch)
            except HomingError as exc:
                self._enter_fault(Fault("homing_failed", str(exc), exc.drive))
                return
            self.q_d[:] = h.q_d
            self.qdot_d[:] = h.qdot_d
            self.qddot_d[:] = h.qddot_d
            if h.phase == "done":
                self._homing_finished()
            elif h.phase == "aborted":
                self.mode = "none"
                self.drive_target = "disabled"
                self._set_state("disabled")

    def _load_sample(self, fresh: bool = False) -> None:
        """Load sample ``traj_k`` into the reference buffers; ``fresh``: loaded outside the
        reference update of this cycle (a new trajectory), so that update must not advance."""
        self._loaded_this_cycle = fresh
        k = self.traj_k
        tr = self.traj
        self.q_d[:] = tr.q[k]
        self.qdot_d[:] = tr.qdot[k]
        self.qddot_d[:] = tr.qddot[k]
        self.Y_d[:] = tr.Y[k]
        self.R[:] = tr.R[k]
        self.X_d[:] = tr.X[k]
        self.traj_k = k + 1

    def _homing_finished(self) -> None:
        """Offsets captured: positions are absolute now.  Hold where the robot is, then move to X0:
        planned here when ``plan_home_move_in_cycle`` (in-process, lockstep: a one-off ~60 ms of
        planning), else requested from the supervisor by the ``home_move`` event, which answers
        with ``run(..., state="homing")`` so nothing is planned inside a real-time cycle."""
        self.offsets[:] = self.homing.offsets_m
        self.homed = True
        self.safety.check_limits = True
        np.add(self.fb.position_m, self.offsets, out=self.q)
        self.velocity.reset(self.q)
        X = self.model.forward_kinematics(self.q, guess=self.model.home_pose)
        self.pose[:] = X
        self.controller.reset(self.q, self.qdot)
        self._hold_pose(X)
        self.events.append(("homed", {"offsets_m": self.offsets.tolist(), "pose": X.tolist()}))
        if not self.plan_home_move_in_cycle:
            self.events.append(("home_move", {"pose": X.tolist(), "duration_s": self.cfg.homing.home_move_s}))
            return
        try:
            from arrowd.planner import plan_move_to

            move = plan_move_to(self.model, X, self.model.home_pose, self.cfg.homing.home_move_s, self.dt)
        except (TrajectoryError, KinematicsError) as exc:
            self._enter_fault(Fault("homing_failed", f"cannot move to the home pose: {exc}"))
            return
        self._start_trajectory(move, state="homing")
        self._loaded_this_cycle = False      # planned inside this cycle's reference update

    def _start_trajectory(self, traj, state: str = "running") -> None:
        self.traj = traj
        self.traj_k = 0
        self.traj_stopping = False
        self.mode = "traj"
        self._progress_total = len(traj)
        self._load_sample(fresh=True)
        if state != self.state:
            self._set_state(state)

    def _trajectory_finished(self, X_end=None) -> None:
        tr = self.traj
        X_end = np.array(tr.X[-1] if X_end is None else X_end)
        del tr
        self.traj = None
        self._hold_pose(X_end)
        self.pose[:] = X_end
        self.events.append(("trajectory_done", {"stopped": self.traj_stopping,
                                                "row_index": self._row_index()}))
        if self.state in ("running", "homing"):
            self._set_state("ready")

    def _controlled_stop(self) -> None:
        """Decelerate to rest along the planned (and checked) path: the rest of the trajectory is
        replayed on a time scale sigma(t) falling smoothly from 1 to 0 over T, so velocity
        sigma qdot, acceleration sigma^2 qddot + sigma' qdot, and the regressor from the
        precomputed parts (JointTrajectory.Yg, .Ya): nothing is planned or evaluated in the cycle.
        T = 1.875 v / stop_decel (the time law's peak |sigma'| is 1.875 / T), at least 20 ms."""
        if self.mode == "homing":
            self.homing.abort()
            return
        if self.mode != "traj" or self.traj is None or self.traj_stopping:
            return
        k = max(self.traj_k - 1, 0)
        v = float(np.max(np.abs(self.traj.qdot[k])))
        self._stop_T = max(1.875 * v / self.cfg.safety.stop_decel_m_s2, 0.02)
        self._stop_t = 0.0
        self._stop_s = float(k)
        self.traj_stopping = True
        self._progress_total = len(self.traj)

    def _load_stop_sample(self) -> None:
        tr = self.traj
        self._stop_t += self.dt
        tau = min(self._stop_t / self._stop_T, 1.0)
        t2 = tau * tau
        sigma = 1.0 - t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
        sigma_dot = -30.0 * t2 * (1.0 - tau) ** 2 / self._stop_T
        self._stop_s = min(self._stop_s + sigma, len(tr) - 1.0)
        k = min(int(self._stop_s), len(tr) - 2)
        f = self._stop_s - k
        q_d, qdot_d, qddot_d = self.q_d, self.qdot_d, self.qddot_d
        np.subtract(tr.q[k + 1], tr.q[k], out=q_d)
        q_d *= f
        q_d += tr.q[k]
        np.multiply(tr.qdot[k], sigma, out=qdot_d)
        np.multiply(tr.qddot[k], sigma * sigma, out=qddot_d)
        qddot_d += sigma_dot * tr.qdot[k]
        Y = self.Y_d
        np.subtract(tr.Y[k], tr.Yg[k], out=Y)
        Y *= sigma * sigma
        Y += tr.Yg[k]
        Y += sigma_dot * tr.Ya[k]
        self.R[:] = tr.R[k]
        self.X_d[:] = tr.X[k] + f * (tr.X[k + 1] - tr.X[k])
        self.traj_k = k + 1
        if tau >= 1.0:
            self._trajectory_finished(self.X_d)

    # ------------------------------------------------------------------ states and faults
    def _set_state(self, state: str) -> None:
        if state != self.state:
            old = self.state
            self.state = state
            self.events.append(("state", {"state": state, "previous": old}))
            log.info("state %s -> %s", old, state)

    def _enter_fault(self, fault: Fault) -> None:
        if self.state in ("fault", "estop"):
            return
        self.fault = fault
        log.error("fault %s: %s", fault.kind, fault.message)
        self.events.append(("fault", fault.as_dict()))
        if fault.drives_healthy and self.drive_target == "enabled" and self.mode != "none":
            if self.mode == "traj":
                self._controlled_stop()
            elif self.mode == "homing":
                self._hold_here_joint()
            # hold stays as it is
        else:
            self.drive_target = "quick_stop"
            self.mode = "none"
        self._set_state("fault")

    def _hold_here_joint(self) -> None:
        """Hold the current joint reference at rest (homing faults: the pose is not known)."""
        self.homing.phase = "idle"
        self.qdot_d.fill(0.0)
        self.qddot_d.fill(0.0)
        self.mode = "hold"

    # ------------------------------------------------------------------ requests
    def _reply(self, rid, ok: bool, result) -> None:
        self.replies.append((rid, ok, result))

    def _take_request(self) -> None:
        rid, method, params = self.requests.popleft()
        try:
            result = getattr(self, "_rq_" + method)(**params)
        except StateRefused as exc:
            self._reply(rid, False, {"code": "refused", "message": str(exc)})
        except (TrajectoryError, KinematicsError) as exc:
            self._reply(rid, False, {"code": "trajectory", "message": str(exc),
                                     "data": getattr(exc, "data", None)})
        except AttributeError:
            self._reply(rid, False, {"code": "unknown", "message": f"unknown request {method!r}"})
        else:
            self._reply(rid, True, result)

    def _refuse_unless(self, *states: str, reason: str | None = None) -> None:
        if self.state not in states:
            raise StateRefused(reason or f"refused in state {self.state} (needs {' or '.join(states)})")

    def _rq_enable(self):
        if self.state == "ready":
            return {"state": self.state}
        self._refuse_unless("disabled")
        if not self.homed:
            raise StateRefused("not homed: use home, which enables the drives and homes")
        self._enable("hold")
        return {"state": self.state}

    def _rq_disable(self):
        if self.state in ("running", "homing"):
            raise StateRefused(f"refused while {self.state}: stop first")
        if self.state in ("fault", "estop"):
            raise StateRefused(f"refused in state {self.state}: reset first")
        self.mode = "none"
        self.drive_target = "disabled"
        self._set_state("disabled")
        return {"state": self.state}

    def _rq_home(self):
        self._refuse_unless("disabled", "ready", reason=f"cannot home in state {self.state}")
        self.homed = False
        self.offsets[:] = 0.0
        self.safety.check_limits = False
        self._set_state("homing")
        if self._drives_enabled(self.fb.statusword) and self.drive_target == "enabled":
            self._pending_enable_then = "homing"
            self._on_enabled()
        else:
            self._enable("homing")
        return {"state": self.state}

    def _rq_run(self, trajectory, state: str = "running"):
        if not self.homed:
            raise StateRefused("not homed")
        if self.state == "running":
            raise StateRefused("a trajectory is running: stop it first or wait until it ends")
        if state == "homing":           # the supervisor's move to X0 that ends homing
            if not (self.state == "homing" and self.mode == "hold"):
                raise StateRefused(f"no homing move expected in state {self.state}")
        else:
            self._refuse_unless("ready")
        err = np.max(np.abs(np.asarray(trajectory.q[0]) - self.q))
        if err > self.cfg.safety.start_tolerance_m:
            exc = TrajectoryError(f"sample 0 is {err * 1e3:.3f} mm (joint space) from the current pose; "
                                  f"the first sample must be within "
                                  f"{self.cfg.safety.start_tolerance_m * 1e3:.3f} mm (use approach)")
            exc.data = {"index": 0, "limit": "start_pose"}
            raise exc
        self._start_trajectory(trajectory, state)
        return {"state": self.state, "samples": len(trajectory), "row_index": self._row_index()}

    def _rq_stop(self):
        if self.state == "running" or (self.state == "homing" and self.mode in ("traj", "homing")):
            self._controlled_stop()
        elif self.state == "homing" and self.mode == "hold" and self.homed:
            self._set_state("ready")          # homed, waiting for the move to X0: stay here
        return {"state": self.state}

    def _rq_abort_homing(self, message: str):
        """The supervisor could not plan or send the move to X0 that ends homing."""
        if self.state == "homing":
            self._enter_fault(Fault("homing_failed", message))
        return {"state": self.state}

    def _rq_estop(self):
        self.drive_target = "quick_stop"
        self.mode = "none"
        self.traj = None
        if self.state != "estop":
            self.events.append(("fault", {"kind": "estop", "drive": None,
                                          "message": "emergency stop requested", "values": {}}))
        self._set_state("estop")
        return {"state": self.state}

    def _rq_reset(self):
        self._refuse_unless("fault", "estop", "disabled", reason=f"nothing to reset in state {self.state}")
        self.fault = None
        self.mode = "none"
        self.traj = None
        self.drive_target = "fault_reset"
        self.safety.reset()
        self._set_state("disabled")
        return {"state": self.state}

    def _rq_set_controller(self, name: str):
        if name not in self.controllers:
            raise StateRefused(f"unknown controller {name!r} (pd, l1, extended_l1)")
        if self.state in ("running", "homing"):
            raise StateRefused(f"cannot change the controller while {self.state}")
        self.controller_name = name
        self.controllers[name].reset(self.q, self.qdot)
        return {"controller": name}

    def _rq_estimates(self):
        return {k: np.asarray(v).tolist() for k, v in self.controller.estimates().items()}

    def _rq_inject(self, **kw):
        """Test hook for the soft plant (no effect on real hardware)."""
        return getattr(self.hw, "inject", lambda **_: None)(**kw)

    # ------------------------------------------------------------------ status and telemetry
    def _row_index(self) -> int:
        """Index in the telemetry ring of this cycle's row (written at the end of the cycle)."""
        return self.telemetry.write_count if self.telemetry is not None else self.cycles - 1

    def _publish(self, latency_s: float, compute_s: float) -> None:
        st = self.status
        st.record_timing(compute_s, latency_s)
        if self.telemetry is not None:
            self._fill_row(self.telemetry.slot(), compute_s, latency_s)
            self.telemetry.commit()
        if self.cycles % self.cfg.loop.status_every and not self.events:
            return
        v = st.views
        st.begin()
        v["state"][0] = STATES.index(self.state)
        v["homed"][0] = self.homed
        v["controller"][0] = CONTROLLER_NAMES.index(self.controller_name)
        v["pose"][:] = self.X_d if self.mode in ("traj", "hold") else self.pose
        v["q"][:] = self.q
        v["force"][:] = self.force
        v["cycles"][0] = self.cycles
        v["overruns"][0] = self.overruns
        v["missed_feedback"][0] = self.missed_feedback
        v["rate_hz"][0] = 1.0 / self.dt
        v["t_s"][0] = self.cycles * self.dt
        if self.mode == "traj":
            v["progress_done"][0] = self.traj_k
            v["progress_total"][0] = self._progress_total
        elif self.mode == "homing":
            v["progress_done"][0] = self.homing.progress * 100
            v["progress_total"][0] = 100
        v["heartbeat"][0] = self.cycles
        v["offsets"][:] = self.offsets
        self.controller.estimates_into(v["theta_hat"], v["sigma_hat"], v["Theta_hat"])
        st.end()

    def _fill_row(self, r: np.ndarray, compute_s: float, latency_s: float) -> None:
        L = self.layout.groups     # name -> slice (a plain dict: no method call per column)
        r[L["t"]] = self.cycles * self.dt
        r[L["q"]] = self.q
        r[L["qd"]] = self.q_d
        r[L["f"]] = self.force
        if self.out is not None:
            r[L["fb"]] = self.out.feedback_n
            r[L["ad"]] = self.out.adaptive_n
            r[L["ff"]] = self.out.feedforward_n
        else:
            r[L["fb"]] = 0.0
            r[L["ad"]] = 0.0
            r[L["ff"]] = 0.0
        r[L["xd"]] = self.X_d
        self.controller.estimates_into(r[L["theta_hat"]], r[L["sigma_hat"]], r[L["est"]])
        r[L["compute_us"]] = compute_s * 1e6
        r[L["latency_us"]] = latency_s * 1e6
        r[L["cycle"]] = self.cycles


class StateRefused(Exception):
    """A request refused in the current state (the message is the reason)."""
