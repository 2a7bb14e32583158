"""The cycle's reference: what the robot should do this cycle (q_d, qdot_d, qddot_d, Y_d, R, X_d).

One source at a time (:class:`arrowd.states.ReferenceMode`): ``hold`` a pose (its regressor and
projector computed once), a precomputed ``trajectory`` (one sample per cycle), ``stopping`` (the rest
of that trajectory on a time scale falling to zero: the controlled stop) or ``homing`` (the
coordinated motion of :mod:`arrowd.homing`).  :meth:`Reference.advance` is the cycle's reference
phase; it reports what ended in that cycle as a :class:`Advance`.  Nothing here is planned or
evaluated per cycle beyond indexing and the stop's time scale; ``hold`` runs the model once (a
one-off, when a motion ends or the drives come on).
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from arrowd.homing import CoordinatedHoming
from arrowd.states import HomingPhase, ReferenceMode


class Advance(Enum):
    """What :meth:`Reference.advance` saw end in this cycle."""

    NOTHING = 0
    TRAJECTORY_DONE = 1     #: the trajectory (or its controlled stop) reached its end: now holding
    HOMING_DONE = 2         #: every home switch latched, at rest: offsets known
    HOMING_ABORTED = 3      #: a stop during homing came to rest
    REFERENCE_LATE = 4      #: a streamed trajectory's next block was not ready (the sample was loaded)


#: what :meth:`Reference.advance` compares each cycle, as module globals (a global's lookup is
#: cheaper than a member's on its class)
_TRAJECTORY, _STOPPING, _HOMING = ReferenceMode.TRAJECTORY, ReferenceMode.STOPPING, ReferenceMode.HOMING
_PHASE_DONE, _PHASE_ABORTED = HomingPhase.DONE, HomingPhase.ABORTED
_NOTHING = Advance.NOTHING


class Reference:
    """Reference buffers of one robot, overwritten in place every cycle.

    :param model: the robot model (``inverse_kinematics``, ``regressor``, ``projector``)
    :param homing: the homing sequence
    :param dt: cycle period, s
    :param stop_decel_m_s2: deceleration of the controlled stop's reference
    """

    def __init__(self, model, homing: CoordinatedHoming, dt: float, stop_decel_m_s2: float):
        n = model.n_joints
        self.model = model
        self.homing = homing
        self.dt = dt
        self.stop_decel_m_s2 = stop_decel_m_s2
        self.mode = ReferenceMode.NONE
        self.q_d = np.zeros(n)
        self.qdot_d = np.zeros(n)
        self.qddot_d = np.zeros(n)
        self.Y_d = np.zeros((n, 4))
        self.R = np.eye(n)
        self.X_d = np.array(model.home_pose, dtype=float)
        self.traj = None
        self.k = 0                     #: next sample of ``traj``
        self.total = 0                 #: samples of the running trajectory (progress)
        self.preloaded = False          #: sample 0 loaded outside this cycle's advance (it keeps it)
        self._stop_T = self._stop_t = self._stop_s = 0.0
        self._zero4 = np.zeros(4)
        # numba: its cache directory is configured first (arrowd.control.jit)
        from arrowd.loop import cycle_kernels

        cycle_kernels.warm_up()
        self._load_sample = cycle_kernels.load_sample
        self._sample_source = cycle_kernels.sample_source
        self._src = np.zeros(24, dtype=np.int64)   # the sample's block: addresses and strides
        self._src_of = None                         # that block (held: its addresses stay valid)
        homing.write_into(self.q_d, self.qdot_d, self.qddot_d)     # homing's reference: these buffers

    @property
    def active(self) -> bool:
        return self.mode is not ReferenceMode.NONE

    @property
    def moving(self) -> bool:
        """A trajectory (or its stop) is being followed."""
        return self.mode in (ReferenceMode.TRAJECTORY, ReferenceMode.STOPPING)

    # ------------------------------------------------------------------ sources
    def clear(self) -> None:
        """No reference (the drives are off or quick-stopping)."""
        self.mode = ReferenceMode.NONE
        self.traj = None
        self._src_of = None

    def hold(self, X: np.ndarray) -> None:
        """Hold pose ``X`` at rest (the model runs once here)."""
        self.X_d[:] = X
        self.q_d[:] = self.model.inverse_kinematics(X)
        self.qdot_d.fill(0.0)
        self.qddot_d.fill(0.0)
        self.Y_d[:] = self.model.regressor(X, self._zero4, self._zero4)
        self.R[:] = self.model.projector(X)
        self.traj = None
        self._src_of = None
        self.mode = ReferenceMode.HOLD

    def hold_joints(self) -> None:
        """Hold the current joint reference at rest (a homing fault: the pose is not known)."""
        self.homing.phase = HomingPhase.IDLE
        self.qdot_d.fill(0.0)
        self.qddot_d.fill(0.0)
        self.mode = ReferenceMode.HOLD

    def start_trajectory(self, traj, *, in_advance: bool = False) -> None:
        """Follow ``traj`` from its sample 0, which is loaded now: this cycle's advance keeps it,
        or, ``in_advance`` (started by what this cycle's advance reported), the next one moves on."""
        self.traj = traj
        self.k = 0
        self.total = len(traj)
        self.mode = ReferenceMode.TRAJECTORY
        self._load(0)
        self.preloaded = not in_advance

    def start_homing(self, q_raw: np.ndarray, switches: np.ndarray) -> None:
        self.homing.start(q_raw, switches)            # q_d = q_start, at rest (into these buffers)
        self.Y_d.fill(0.0)
        self.R[:] = np.eye(self.q_d.size)
        self.mode = ReferenceMode.HOMING

    def stop(self) -> None:
        """Controlled stop: decelerate to rest along the planned (and checked) path.

        The rest of the trajectory is replayed on a time scale sigma(t) falling smoothly from 1 to 0
        over T: velocity sigma qdot, acceleration sigma^2 qddot + sigma' qdot, the regressor from the
        precomputed parts (``JointTrajectory.Yg``, ``.Ya``).  T = 1.875 v / stop_decel (the time
        law's peak |sigma'| is 1.875 / T), at least 20 ms.  During homing: the homing decelerates.
        """
        if self.mode is ReferenceMode.HOMING:
            self.homing.abort()
            return
        if self.mode is not ReferenceMode.TRAJECTORY:
            return
        k = max(self.k - 1, 0)
        blk, j, _ = self.traj.locate(k)
        v = float(np.max(np.abs(blk.qdot[j])))
        self._stop_T = max(1.875 * v / self.stop_decel_m_s2, 0.02)
        self._stop_t = 0.0
        self._stop_s = float(k)
        self.mode = ReferenceMode.STOPPING

    # ------------------------------------------------------------------ the phase
    def advance(self, q_raw: np.ndarray, switches: np.ndarray, periods: int = 1) -> Advance:
        """One cycle of the reference, ``periods`` periods after the last (more than one after an
        overrun: a trajectory skips the samples whose time has passed, as the robot did not wait).

        :raises arrowd.homing.HomingError: homing failed."""
        mode = self.mode
        if mode is _TRAJECTORY:
            if self.preloaded:
                self.preloaded = False
            else:
                k = self.k + periods - 1
                if k < len(self.traj):
                    if self._load(k):
                        return Advance.REFERENCE_LATE
                else:
                    self.hold(np.array(self.traj.final_pose))
                    return Advance.TRAJECTORY_DONE
        elif mode is _STOPPING:
            if self._stop_sample(periods):
                self.hold(self.X_d.copy())
                return Advance.TRAJECTORY_DONE
        elif mode is _HOMING:
            h = self.homing
            h.step(q_raw, switches)                   # q_d, qdot_d, qddot_d written in place
            if h.phase is _PHASE_DONE:
                return Advance.HOMING_DONE
            if h.phase is _PHASE_ABORTED:
                self.clear()
                return Advance.HOMING_ABORTED
        return _NOTHING

    # ------------------------------------------------------------------ samples
    def _load(self, k: int) -> bool:
        """Sample k into the buffers (the kernel ``cycle_kernels.load_sample``, as on the steady
        path); True when it came late (see :meth:`RingTrajectory.locate`).
        :raises arrowd.trajectory.ring.ReferenceUnderrun: sample k is not in the ring."""
        blk, j, late = self.traj.locate(k)
        if blk is not self._src_of:
            src = self._sample_source(blk)
            if src is None:
                raise TypeError("a trajectory's arrays must be float64")
            self._src[:] = src
            self._src_of = blk
        self._load_sample(self._src, 0, j, self.q_d, self.qdot_d, self.qddot_d, self.Y_d, self.R, self.X_d)
        self.traj.check(k)
        self.k = k + 1
        return late

    def _stop_sample(self, periods: int = 1) -> bool:
        """Load the next sample of the controlled stop, ``periods`` periods on; True once at rest."""
        tr = self.traj
        self._stop_t += self.dt * periods
        tau = min(self._stop_t / self._stop_T, 1.0)
        t2 = tau * tau
        sigma = 1.0 - t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
        sigma_dot = -30.0 * t2 * (1.0 - tau) ** 2 / self._stop_T
        end = tr.available_end(int(self._stop_s))      # a ring: the blocks ready from here on
        self._stop_s = min(self._stop_s + sigma * periods, end - 1.0)
        k = min(int(self._stop_s), end - 2)
        f = self._stop_s - k
        blk, j, _ = tr.locate(k)                  # rows j and j + 1 are in one block
        q_d, qdot_d, qddot_d = self.q_d, self.qdot_d, self.qddot_d
        np.subtract(blk.q[j + 1], blk.q[j], out=q_d)
        q_d *= f
        q_d += blk.q[j]
        np.multiply(blk.qdot[j], sigma, out=qdot_d)
        np.multiply(blk.qddot[j], sigma * sigma, out=qddot_d)
        qddot_d += sigma_dot * blk.qdot[j]
        Y = self.Y_d
        np.subtract(blk.Y[j], blk.Yg[j], out=Y)
        Y *= sigma * sigma
        Y += blk.Yg[j]
        Y += sigma_dot * blk.Ya[j]
        self.R[:] = blk.R[j]
        np.subtract(blk.X[j + 1], blk.X[j], out=self.X_d)
        self.X_d *= f
        self.X_d += blk.X[j]
        tr.check(k)
        self.k = k + 1
        return tau >= 1.0
