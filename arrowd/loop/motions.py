"""The drives and motions part of :class:`arrowd.loop.cycle.Cycle`: asking the drives for
operation enabled (and the fault when they do not get there or drop out), then what the cycle does
once they are (hold, homing), forgetting and capturing the homing's offsets, and starting a
trajectory.  Called from the cycle's phases and requests (``arrowd.loop.requests``), never from a
steady cycle.

Homing (``home``) from any pose: a homed robot first moves to X0 on the offsets it has (a planned
move, as the one that ends homing), so that the switch search starts next to the switches; an
unhomed one searches from where it is (:mod:`arrowd.homing` keeps that search in the workspace).

:class:`DriveMotions` is a mixin: ``Cycle`` is the one object the rest of the code uses, and the
attributes these methods read (``hw``, ``reference``, ``controllers``, ``q``, ...) are its own.
"""

from __future__ import annotations

import numpy as np

from arrowd.errors import KinematicsError, TrajectoryError
from arrowd.safety import Fault
from arrowd.states import LATCHED, DaemonState as S, EventTopic, FaultKind, ReferenceMode
from arrowd.trajectory.plan import approach_duration, plan_move_to

#: cycles the drives get to reach OPERATION ENABLED, at least (else one second's worth)
ENABLE_MIN_CYCLES = 10


class DriveMotions:
    """The drives' enable and the motions of :class:`arrowd.loop.cycle.Cycle` (see the module's
    text)."""

    # ------------------------------------------------------------------ drives
    def _check_drives(self, fb) -> Fault | None:
        """Drive states while the drives are asked to be enabled: faulted, dropped out, too slow."""
        if fb.all_enabled and not self._enable_deadline:
            return None                # every drive applies its force: nothing to do
        hw = self.hw
        if fb.any_faulted and self.state not in LATCHED:
            i = int(np.argmax(fb.faulted))
            return self.fault_of(FaultKind.DRIVE_FAULT, f"drive {i + 1} reports a fault: {hw.drive_state(i)}",
                                 i + 1, {"state": hw.drive_state(i)})
        if not fb.all_enabled:
            i = int(np.argmin(fb.enabled))
            if self._enable_deadline == 0 and self.reference.active:
                return self.fault_of(FaultKind.DRIVE_FAULT, f"drive {i + 1} left OPERATION ENABLED "
                                     f"(now {hw.drive_state(i)})", i + 1, {"state": hw.drive_state(i)})
            if self._enable_deadline and self.cycles > self._enable_deadline:
                return self.fault_of(FaultKind.DRIVE_FAULT, f"drive {i + 1} did not reach OPERATION "
                                     f"ENABLED: stuck in {hw.drive_state(i)}", i + 1,
                                     {"state": hw.drive_state(i)})
            return None
        if self._enable_deadline:
            self._enable_deadline = 0
            self._on_enabled()
        return None

    # ------------------------------------------------------------------ motions
    def enable_drives(self, then: ReferenceMode) -> None:
        """Ask the drives for operation enabled; ``then`` (hold | homing) once they are."""
        self.hw.activate()
        self._then = then
        self._enable_deadline = self.cycles + max(ENABLE_MIN_CYCLES, int(1.0 / self.dt))
        self.reference.clear()

    def _on_enabled(self) -> None:
        then, self._then = self._then, None
        self.velocity.reset(self.q)
        if then is ReferenceMode.HOMING and not self.search_after_move:
            self.start_homing()
        else:
            self._hold_here()
            if then is ReferenceMode.HOMING:
                self._move_home(self.pose.copy(), self._home_first_s(self.pose), in_advance=False)
            else:
                self.set_state(S.READY)

    def begin_homing(self) -> None:
        """``home`` (state homing already): homed, to X0 on the known offsets first and then the
        switch search (:meth:`home_move_done`); unhomed, the search from here.  The drives are
        enabled first when they are not."""
        self.search_after_move = self.homed
        if not self.homed:
            self.unhome()
        if not (self.fb.all_enabled and self.hw.request == "enabled"):
            self.enable_drives(then=ReferenceMode.HOMING)
        elif self.homed:
            X = self.reference.X_d.copy() if self.reference.mode is ReferenceMode.HOLD else self.pose.copy()
            self._move_home(X, self._home_first_s(X), in_advance=False)
        else:
            self.start_homing()

    def home_move_done(self, stopped: bool) -> bool:
        """A trajectory ended in state homing: True when it was the move to X0 before the search,
        and the search has begun (the offsets forgotten); False leaves the cycle to its usual end
        of a move (``ready``).  A stop during that move ends homing there, homed as before."""
        if not self.search_after_move:
            return False
        self.search_after_move = False
        if stopped:
            return False
        self.unhome()
        self.start_homing()
        return True

    def _into_workspace(self, X: np.ndarray) -> np.ndarray:
        """X, or the nearest pose of the workspace box when X is just outside it (a search begun at
        the box's edge, a sag under gravity with the drives off) and that pose is within
        ``safety.start_tolerance_m`` of X in joint space: the move to X0 starts inside the box, as
        the trajectory checks require, with at most the tolerance a ``run``'s first sample has."""
        ws = self.cfg.robot.workspace
        inside = np.clip(X, (ws.x_m[0], ws.y_m[0], ws.z_m[0], ws.theta_rad[0]),
                         (ws.x_m[1], ws.y_m[1], ws.z_m[1], ws.theta_rad[1]))
        if np.array_equal(inside, X):
            return X
        try:
            step = np.max(np.abs(self.model.inverse_kinematics(inside) - self.model.inverse_kinematics(X)))
        except KinematicsError:
            return X
        return inside if step <= self.cfg.safety.start_tolerance_m else X

    def _home_first_s(self, X: np.ndarray) -> float:
        """The duration of the move to X0 before the search: the largest carriage travel at an
        average ``homing.pre_search_speed_m_s`` (``arrowd.trajectory.plan.approach_duration``), at
        least ``homing.home_move_s``."""
        h = self.cfg.homing
        return approach_duration(self.model, X, self.model.home_pose, h.pre_search_speed_m_s, h.home_move_s)

    def start_homing(self) -> None:
        fb = self.fb
        self.reference.start_homing(fb.position_m, fb.home_switch)
        self.homing_controller.reset(self.q, self.qdot)

    def unhome(self) -> None:
        """Forget the homing offsets (a new homing begins).  This cycle's q was built with them:
        it becomes the raw position now, so the homing controller never sees the offset as an
        error (the velocity is unchanged: the offset was constant)."""
        self.homed = False
        self.offsets[:] = 0.0
        self.safety.check_limits = False
        if self.fb is not None:
            np.copyto(self.q, self.fb.position_m)
            self.velocity.reset(self.q, self.qdot)

    def _hold_here(self) -> None:
        X = self.model.forward_kinematics(self.q, guess=self.pose)
        self.pose[:] = X
        self.controller.reset(self.q, self.qdot)
        self.reference.hold(X)

    def start_trajectory(self, traj, state: S = S.RUNNING, *, in_advance: bool = False) -> None:
        self.reference.start_trajectory(traj, in_advance=in_advance)
        if state != self.state:
            self.set_state(state)

    def _homing_finished(self) -> None:
        """Offsets captured: positions are absolute now.  Hold where the robot is, then move to X0
        (:meth:`_move_home`: planned here in-process, in lockstep, a one-off planning; else by the
        supervisor, so nothing is planned inside a real-time cycle)."""
        self.offsets[:] = self.reference.homing.offsets_m
        self.homed = True
        self.safety.check_limits = True
        np.add(self.fb.position_m, self.offsets, out=self.q)
        self.velocity.reset(self.q)
        X = self.model.forward_kinematics(self.q, guess=self.model.home_pose)
        self.pose[:] = X
        self.controller.reset(self.q, self.qdot)
        self.reference.hold(X)
        self.emit(EventTopic.HOMED, {"offsets_m": self.offsets.tolist(), "pose": X.tolist()})
        self._move_home(X, self.cfg.homing.home_move_s, in_advance=True)

    def _move_home(self, X: np.ndarray, duration_s: float, *, in_advance: bool) -> None:
        """The planned move from X (held) to X0 in state homing: planned here when
        ``plan_home_move_in_cycle``, else requested from the supervisor by the ``home_move`` event
        (answered with ``run(..., state="homing")``)."""
        X = self._into_workspace(X)
        if not self.plan_home_move_in_cycle:
            self.emit(EventTopic.HOME_MOVE, {"pose": X.tolist(), "duration_s": duration_s})
            return
        try:
            move = plan_move_to(self.model, X, self.model.home_pose, duration_s, self.dt)
        except (TrajectoryError, KinematicsError) as exc:
            self.enter_fault(self.fault_of(FaultKind.HOMING_FAILED, f"cannot move to the home pose: {exc}"))
            return
        self.start_trajectory(move, S.HOMING, in_advance=in_advance)
