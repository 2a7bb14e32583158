"""Joint-space trajectories with their precomputed per-sample terms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arrowd.errors import KinematicsError, TrajectoryError


@dataclass(frozen=True)
class JointTrajectory:
    """A desired motion sampled at the controller period ``dt``.

    Arrays (N = ``len(traj)`` samples, sample k at time ``t[k]``):

    - ``t`` (N,) s; ``X``, ``Xdot``, ``Xddot`` (N, 4): desired pose (x, y, z, theta) and derivatives;
    - ``q``, ``qdot``, ``qddot`` (N, n): q = IK(X), qdot = J_m Xdot, qddot = J_m Xddot + Jdot_m Xdot;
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
        from dataclasses import fields

        return JointTrajectory(self.dt, *(getattr(self, f.name)[:n] for f in fields(self)[1:]))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def sample(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qdot_d, qddot_d, Y_d, R) of sample k (views, no copies)."""
        return self.q[k], self.qdot[k], self.qddot[k], self.Y[k], self.R[k]


def joint_trajectory(model, t, X, Xdot, Xddot, dt: float | None = None, *,
                     check: bool = True) -> JointTrajectory:
    """Joint-space trajectory from Cartesian samples already on the controller grid.

    :param t: (N,) sample times, spaced by ``dt`` (inferred from t when not given)
    :param X, Xdot, Xddot: (N, 4) desired pose, velocity, acceleration
    :param check: refuse the whole trajectory when a sample breaks a workspace limit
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
            raise TrajectoryError(f"sample {k} (t = {t[k]:.6g} s): {name} is not finite")
    if dt is None:
        dt = float(t[1] - t[0]) if N > 1 else 0.0
    if check and hasattr(model, "first_violation"):
        bad = model.first_violation(X)
        if bad is not None:
            k, limit, message = bad
            raise TrajectoryError(f"sample {k} (t = {t[k]:.6g} s) breaks the {limit} limit: {message}")
    try:
        q = model.inverse_kinematics(X)
        Jm = model.inverse_jacobian(X)
        Jd = model.inverse_jacobian_dot(X, Xdot)
    except KinematicsError as exc:
        raise TrajectoryError(f"trajectory cannot be converted to joint space: {exc}") from exc
    qdot = np.einsum("kij,kj->ki", Jm, Xdot)
    qddot = np.einsum("kij,kj->ki", Jm, Xddot) + np.einsum("kij,kj->ki", Jd, Xdot)
    Y = model.regressor(X, Xdot, Xddot)
    R = model.projector(X)
    zero = np.zeros_like(X)
    Yg = model.regressor(X, zero, zero)
    Ya = model.regressor(X, zero, Xdot) - Yg
    arrays = [t, X, Xdot, Xddot, q, qdot, qddot, Y, R, Jm, Yg, Ya]
    for a in arrays:
        a.flags.writeable = False
    return JointTrajectory(float(dt), *arrays)


def from_samples(model, t, X, Xdot=None, Xddot=None, dt: float = 2e-4, *,
                 check: bool = True) -> JointTrajectory:
    """Resample a Cartesian trajectory given at times ``t`` onto the controller grid and convert it.

    Interpolation, per pose component: with X, Xdot and Xddot a quintic Hermite per interval (exact
    for quintic moves, the knots reproduced exactly); with X and Xdot a cubic Hermite; with X only a
    cubic spline (not-a-knot).  Derivatives come from the interpolant, so they are consistent with X.
    The grid is t[0] + k dt for k = 0 .. floor((t[-1] - t[0]) / dt).

    :raises TrajectoryError: times not strictly increasing, shapes wrong, or a sample refused by
        :func:`joint_trajectory`
    """
    from scipy.interpolate import BPoly, CubicHermiteSpline, CubicSpline

    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise TrajectoryError(f"t must be a 1-D array of at least 2 times, got shape {t.shape}")
    if X.shape != (t.shape[0], 4):
        raise TrajectoryError(f"X must have shape ({t.shape[0]}, 4), got {X.shape}")
    steps = np.diff(t)
    if not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0))) + 1
        raise TrajectoryError(f"sample {k}: times must increase strictly (t = {t[k - 1]:.6g}, {t[k]:.6g} s)")
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    tg = t[0] + dt * np.arange(n)
    if Xdot is not None:
        Xdot = np.asarray(Xdot, dtype=float)
        if Xdot.shape != X.shape:
            raise TrajectoryError(f"Xdot must have shape {X.shape}, got {Xdot.shape}")
    if Xddot is not None:
        if Xdot is None:
            raise TrajectoryError("Xddot needs Xdot")
        Xddot = np.asarray(Xddot, dtype=float)
        if Xddot.shape != X.shape:
            raise TrajectoryError(f"Xddot must have shape {X.shape}, got {Xddot.shape}")
    out = np.empty((3, n, 4))
    for j in range(4):
        if Xddot is not None:
            f = BPoly.from_derivatives(t, np.stack([X[:, j], Xdot[:, j], Xddot[:, j]], axis=1))
        elif Xdot is not None:
            f = CubicHermiteSpline(t, X[:, j], Xdot[:, j])
        else:
            f = CubicSpline(t, X[:, j])
        out[0, :, j] = f(tg)
        out[1, :, j] = f.derivative(1)(tg)
        out[2, :, j] = f.derivative(2)(tg)
    return joint_trajectory(model, tg, out[0], out[1], out[2], dt, check=check)
