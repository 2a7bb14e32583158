"""Joint-space trajectories with their precomputed per-sample terms."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from arrowd.errors import TrajectoryError


@dataclass(frozen=True)
class JointTrajectory:
    """A desired motion sampled at the controller period ``dt``.

    Arrays (N = ``len(traj)`` samples, sample k at time ``t[k]``):

    - ``t`` (N,) s; ``X``, ``Xdot``, ``Xddot`` (N, 4): desired pose (x, y, z, theta) and
      derivatives;
    - ``q``, ``qdot``, ``qddot`` (N, n): q = IK(X), qdot = J_m Xdot,
      qddot = J_m Xddot + Jdot_m Xdot;
    - ``Y`` (N, n, 4): regressor Y(q_d, qdot_d, qddot_d) of eq. 19 (extended L1's feedforward);
    - ``R`` (N, n, n): projector (J_m^T)^+ J_m^T of eq. 23 at the desired pose;
    - ``Jm`` (N, n, 4): inverse Jacobian at the desired pose;
    - ``Yg`` (N, n, 4): the regressor at rest, Y(X, 0, 0) (gravity only), and ``Ya`` (N, n, 4):
      Y(X, 0, Xdot) - Yg.  With them the regressor of the same path run on a time scale sigma(t)
      (velocity sigma Xdot, acceleration sigma^2 Xddot + sigma' Xdot: a controlled stop along the
      path) is ``Yg + sigma^2 (Y - Yg) + sigma' Ya``, exactly (Y is linear in the acceleration,
      quadratic in the velocity, affine through gravity), so no regressor is evaluated in the cycle.

    The arrays are read-only views meant to be indexed in the cycle: ``sample(k)`` returns the
    per-step arguments of a controller's ``step`` without copying.
    """

    dt: float
    t: np.ndarray
    X: np.ndarray
    Xdot: np.ndarray
    Xddot: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    Y: np.ndarray
    R: np.ndarray
    Jm: np.ndarray
    Yg: np.ndarray
    Ya: np.ndarray

    def __len__(self) -> int:
        return self.t.shape[0]

    def head(self, n: int) -> "JointTrajectory":
        """The first ``n`` samples (views)."""
        return self.rows(0, n)

    def rows(self, a: int, b: int) -> "JointTrajectory":
        """Samples ``a .. b - 1`` (views)."""
        return JointTrajectory(self.dt, *(getattr(self, f.name)[a:b] for f in fields(self)[1:]))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    # the interface of a trajectory the cycle follows (a ring of blocks has the same)
    streamed = False

    @property
    def final_pose(self) -> np.ndarray:
        return self.X[-1]

    def locate(self, k: int) -> tuple["JointTrajectory", int, bool]:
        """(arrays holding sample k, its row, late): the whole trajectory, row k, never late."""
        return self, k, False

    def check(self, k: int) -> None:
        """Nothing to check: the arrays do not change."""

    def available_end(self, k: int) -> int:
        return self.t.shape[0]

    def sample(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qdot_d, qddot_d, Y_d, R) of sample k (views, no copies)."""
        return self.q[k], self.qdot[k], self.qddot[k], self.Y[k], self.R[k]


#: the arrays of a JointTrajectory, in its fields' order (a ring slot holds the same)
ARRAY_NAMES = tuple(f.name for f in fields(JointTrajectory))[1:]


def joint_trajectory(model, t, X, Xdot, Xddot, dt: float | None = None, *,
                     check: bool = True, first_sample: int = 0,
                     out: dict | None = None) -> JointTrajectory:
    """Joint-space trajectory from Cartesian samples already on the controller grid.

    The terms and the workspace check are the model's, in one pass
    (:meth:`arrowd.model.RobotModel.trajectory_terms`: the rail-and-arm layout's compiled kernel).

    :param t: (N,) sample times, spaced by ``dt`` (inferred from t when not given)
    :param X, Xdot, Xddot: (N, 4) desired pose, velocity, acceleration
    :param check: refuse the whole trajectory when a sample breaks a workspace limit
    :param first_sample: the index of row 0 in the whole trajectory (a block of it), for messages
    :param out: arrays of at least N rows, by the trajectory's array names, that hold the result
        (a ring slot: the model writes the terms into them)
    :raises TrajectoryError: a sample is outside the workspace, unreachable or near a singularity
        (the message names the sample index and time)
    """
    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float)
    Xdot = np.asarray(Xdot, dtype=float)
    Xddot = np.asarray(Xddot, dtype=float)
    N = t.shape[0]
    for name, a in (("X", X), ("Xdot", Xdot), ("Xddot", Xddot)):
        if a.shape != (N, 4):
            raise TrajectoryError(f"{name} must have shape ({N}, 4), got {a.shape}")
        if not np.all(np.isfinite(a)):
            k = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
            raise TrajectoryError(f"sample {k + first_sample} (t = {t[k]:.6g} s): {name} is not "
                                  f"finite")
    if dt is None:
        dt = float(t[1] - t[0]) if N > 1 else 0.0
    first, _, terms = model.trajectory_terms(X, Xdot, Xddot, out=out)
    if first >= 0 and check:
        limit, message = model.pose_violations(X[first])[0]
        raise TrajectoryError(f"sample {first + first_sample} (t = {t[first]:.6g} s) breaks the "
                              f"{limit} limit: {message}")
    if first >= 0:                      # unchecked: only a sample without terms is refused
        defined = np.isfinite(terms[4]).all(axis=(1, 2))
        if not defined.all():
            k = int(np.argmin(defined))
            why = next(m for limit, m in model.pose_violations(X[k]) if limit in ("reach", "condition"))
            raise TrajectoryError(f"trajectory cannot be converted to joint space: {why}")
    q, qdot, qddot, Jm, Y, R, Yg, Ya = terms
    arrays = [t, X, Xdot, Xddot, q, qdot, qddot, Y, R, Jm, Yg, Ya]
    if out is not None:
        views = []
        for name, a in zip(ARRAY_NAMES, arrays):
            v = out[name][:N]
            if v.ctypes.data != a.ctypes.data:      # (the model wrote the terms in place)
                v[...] = a
            views.append(v.view())
        arrays = views
    for a in arrays:
        a.flags.writeable = False
    return JointTrajectory(float(dt), *arrays)
