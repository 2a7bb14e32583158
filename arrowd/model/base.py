"""The robot-model interface and the dynamics shared by every rail-actuated layout.

A layout implements the kinematics (``inverse_kinematics``, ``inverse_jacobian``,
``inverse_jacobian_dot``, ``jacobians``); this base class builds on them the forward and inverse
dynamics of the paper (eqs. 4-5, with the correction of docs/GEOMETRY.md), the regressor (eq. 19), the
projector (eq. 23), forward kinematics by Gauss-Newton, and the defaults of a layout defined by
its kinematics and ``pose_violations`` alone: the terms of a desired motion (``trajectory_terms``,
numpy) and the check of many poses (``first_violation``).  The rail-and-arm layout overrides both
with its compiled kernel (:mod:`arrowd.model.kernels`).

Array conventions: a pose ``X`` is (x, y, z, theta) in m and rad.  Most methods accept a batch, i.e.
arrays of shape ``(..., 4)``, and return ``(..., 6)``, ``(..., 6, 4)`` and so on.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from arrowd.errors import KinematicsError, WorkspaceError

THETA_NAMES = ("m_as", "m_ap", "m_p", "I_p")
#: the per-sample terms in the order of ``trajectory_terms`` (by JointTrajectory's names)
TERM_NAMES = ("q", "qdot", "qddot", "Jm", "Y", "R", "Yg", "Ya")
#: the friction parameters that ``friction_regressor``'s columns multiply: N s/m and N
FRICTION_NAMES = ("viscous_n_s_per_m", "coulomb_n")


def friction_columns(qdot: np.ndarray, smoothing_m_s: float, out: np.ndarray | None = None) -> np.ndarray:
    """(..., n, 2): per joint (qdot_i, tanh(qdot_i / smoothing_m_s)): one viscous coefficient and
    one Coulomb force shared by the rails, F_i = b qdot_i + F_c tanh(qdot_i / v_s).  ``out``: a
    preallocated (n, 2) array for one sample (the controller's step)."""
    qdot = np.asarray(qdot, dtype=float)
    if out is None:
        out = np.empty(qdot.shape + (2,))
    out[..., 0] = qdot
    np.tanh(qdot / smoothing_m_s, out=out[..., 1])
    return out


class RobotModel(ABC):
    """Kinematics and rigid-body dynamics of a redundantly actuated platform.

    Subclasses set ``n_joints``, ``gravity``, ``joint_mass_masks`` (S and P of docs/GEOMETRY.md: which
    joint carries which mass parameter), ``theta_true`` and the workspace attributes.
    """

    n_joints: int
    gravity: float
    #: (2, n) masks: row 0 selects joints with mass m_as (S), row 1 joints with m_ap (P)
    joint_mass_masks: np.ndarray
    #: Theta = (m_as, m_ap, m_p, I_p) of the model's own configuration (kg, kg m^2)
    theta_true: np.ndarray
    home_pose: np.ndarray

    # ------------------------------------------------------------ kinematics (layout-specific)
    @abstractmethod
    def inverse_kinematics(self, X: np.ndarray) -> np.ndarray:
        """q = IK(X); raises KinematicsError when an arm cannot reach."""

    @abstractmethod
    def inverse_jacobian(self, X: np.ndarray) -> np.ndarray:
        """J_m (n, 4) with qdot = J_m Xdot (eq. 3: J_m = J_q^-1 J_x)."""

    @abstractmethod
    def inverse_jacobian_dot(self, X: np.ndarray, Xdot: np.ndarray) -> np.ndarray:
        """dJ_m/dt along the motion (X, Xdot)."""

    @abstractmethod
    def jacobians(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J_q (n, n) diagonal, J_x (n, 4)) of eq. 3."""

    # ------------------------------------------------------------ derived kinematics
    def joint_velocity(self, X: np.ndarray, Xdot: np.ndarray) -> np.ndarray:
        return np.einsum("...ij,...j->...i", self.inverse_jacobian(X), Xdot)

    def joint_acceleration(self, X, Xdot, Xddot) -> np.ndarray:
        """qddot = J_m Xddot + Jdot_m Xdot."""
        Jm = self.inverse_jacobian(X)
        Jd = self.inverse_jacobian_dot(X, Xdot)
        return np.einsum("...ij,...j->...i", Jm, Xddot) + np.einsum("...ij,...j->...i", Jd, Xdot)

    def forward_kinematics(self, q: np.ndarray, guess: np.ndarray | None = None, *,
                           tol: float = 1e-13, max_iter: int = 50) -> np.ndarray:
        """X from q by Gauss-Newton on q - IK(X) (least squares for the redundant joints).

        Raises KinematicsError when it does not converge within ``max_iter`` steps.
        """
        q = np.asarray(q, dtype=float)
        X = np.array(self.home_pose if guess is None else guess, dtype=float)
        for _ in range(max_iter):
            try:
                residual = q - self.inverse_kinematics(X)
            except KinematicsError as exc:
                raise KinematicsError(f"forward kinematics left the reachable set: {exc}") from exc
            step = np.linalg.lstsq(self.inverse_jacobian(X), residual, rcond=None)[0]
            X += step
            if np.max(np.abs(step)) < tol:
                return X
        raise KinematicsError(f"forward kinematics did not converge in {max_iter} iterations "
                              f"for q = {np.array2string(q, precision=6)}")

    # ------------------------------------------------------------ dynamics
    def mass_matrices(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(diagonal of M_a (n,), diagonal of M_p (4,)) for Theta = (m_as, m_ap, m_p, I_p)."""
        th = self.theta_true if theta is None else np.asarray(theta, dtype=float)
        ma = th[0] * self.joint_mass_masks[0] + th[1] * self.joint_mass_masks[1]
        mp = np.array([th[2], th[2], th[2], th[3]])
        return ma, mp

    def gravity_vector(self) -> np.ndarray:
        """G of eq. 2: (0, 0, -g, 0)."""
        return np.array([0.0, 0.0, -self.gravity, 0.0])

    def forward_dynamics(self, X, Xdot, force, theta=None, platform_force=None) -> np.ndarray:
        """Xddot = H Gamma - Lambda Xdot + A_G (eq. 4, Lambda corrected, Lambda_c = 0).

        ``platform_force`` is an optional generalised force (4,) acting on the platform.
        """
        ma, mp = self.mass_matrices(theta)
        Jm = self.inverse_jacobian(X)
        Jd = self.inverse_jacobian_dot(X, Xdot)
        W = np.diag(mp) + Jm.T @ (ma[:, None] * Jm)
        rhs = Jm.T @ (np.asarray(force, dtype=float) - ma * (Jd @ Xdot)) + mp[2] * self.gravity_vector()
        if platform_force is not None:
            rhs = rhs + platform_force
        return np.linalg.solve(W, rhs)

    def inverse_dynamics(self, X, Xdot, Xddot, theta=None) -> np.ndarray:
        """Minimum-norm Gamma producing Xddot (eq. 5):
        Gamma = (J_m^T)^+ [J_m^T M_a qddot + M_p Xddot - m_p G]."""
        return self.regressor(X, Xdot, Xddot) @ (self.theta_true if theta is None else np.asarray(theta))

    def regressor(self, X, Xdot, Xddot) -> np.ndarray:
        """Y (..., n, 4) with Y Theta = inverse dynamics (eq. 19); columns R S qddot, R P qddot,
        (J_m^T)^+ (xddot, yddot, zddot + g, 0), (J_m^T)^+ (0, 0, 0, thetaddot)."""
        X = np.asarray(X, dtype=float)
        Xddot = np.asarray(Xddot, dtype=float)
        Jm = self.inverse_jacobian(X)
        qdd = (np.einsum("...ij,...j->...i", Jm, Xddot)
               + np.einsum("...ij,...j->...i", self.inverse_jacobian_dot(X, Xdot), Xdot))
        JmT_pinv = self._jmt_pinv(Jm)                                     # (..., n, 4)
        R = np.einsum("...ik,...jk->...ij", JmT_pinv, Jm)                 # (J_m^T)^+ J_m^T
        return self._regressor_columns(JmT_pinv, R, qdd, Xddot)

    def _regressor_columns(self, JmT_pinv, R, qdd, Xddot) -> np.ndarray:
        """The columns of eq. 19 from (J_m^T)^+, R and the joint acceleration."""
        S, P = self.joint_mass_masks
        out = np.empty(Xddot.shape[:-1] + (self.n_joints, 4))
        out[..., 0] = np.einsum("...ij,...j->...i", R, S * qdd)
        out[..., 1] = np.einsum("...ij,...j->...i", R, P * qdd)
        a = Xddot.copy()
        a[..., 2] += self.gravity
        out[..., 2] = np.einsum("...ij,...j->...i", JmT_pinv[..., :3], a[..., :3])
        out[..., 3] = JmT_pinv[..., 3] * Xddot[..., 3:4]
        return out

    def trajectory_terms(self, X, Xdot, Xddot, *, out: dict | None = None,
                         check_condition: bool = True, regressor_only: bool = False):
        """The terms of a desired motion (N, 4) and its workspace check: ``(first, limit, terms)``.

        ``terms`` = (q, qdot, qddot, J_m, Y, R, Y_g, Y_a), each (N, ...): q = IK(X),
        qdot = J_m Xdot, qddot = J_m Xddot + Jdot_m Xdot, Y (eq. 19), R (eq. 23),
        Y_g = Y(X, 0, 0), Y_a = Y(X, 0, Xdot) - Y_g (see :class:`arrowd.trajectory.JointTrajectory`);
        ``first``: the first sample that breaks a workspace limit, or -1, and ``limit`` the name of
        the first limit it breaks (the first of :meth:`pose_violations`), or None.  A sample whose
        terms are not defined (unreachable) has NaN terms.  ``out``: arrays of at least N rows by
        the trajectory's names to hold the terms; ``check_condition`` False: a layout may skip the
        condition of J_m (poses checked before); ``regressor_only``: only Y is needed (a layout may
        leave the other terms undefined).

        This default is a layout defined by its kinematics alone: the terms in numpy from
        :meth:`inverse_kinematics`, :meth:`inverse_jacobian` and :meth:`inverse_jacobian_dot` (each
        evaluated once), the check by :meth:`first_violation`, every limit checked.  A layout with
        its own kernel (the rail-and-arm one) overrides it with the same signature and return."""
        X = np.asarray(X, dtype=float)
        Xdot = np.asarray(Xdot, dtype=float)
        Xddot = np.asarray(Xddot, dtype=float)
        bad = self.first_violation(X)
        first, limit = (-1, None) if bad is None else (bad[0], bad[1])
        try:
            terms = self._terms_from_kinematics(X, Xdot, Xddot)
        except KinematicsError:             # a sample unreachable: its terms NaN, the others' own
            N, n = X.shape[0], self.n_joints
            terms = tuple(np.full((N,) + shape, np.nan)
                          for shape in ((n,), (n,), (n,), (n, 4), (n, 4), (n, n), (n, 4), (n, 4)))
            for k in range(X.shape[0]):
                try:
                    row = self._terms_from_kinematics(X[k:k + 1], Xdot[k:k + 1], Xddot[k:k + 1])
                except KinematicsError:
                    continue
                for a, r in zip(terms, row):
                    a[k] = r[0]
        if out is not None:
            views = tuple(out[name][:X.shape[0]] for name in TERM_NAMES)
            for v, a in zip(views, terms):
                v[...] = a
            terms = views
        return first, limit, terms

    def _terms_from_kinematics(self, X, Xdot, Xddot) -> tuple[np.ndarray, ...]:
        """:meth:`trajectory_terms`' terms in numpy, batched; raises KinematicsError where a pose
        is unreachable."""
        q = self.inverse_kinematics(X)
        Jm = self.inverse_jacobian(X)
        Jd = self.inverse_jacobian_dot(X, Xdot)
        qdot = np.einsum("kij,kj->ki", Jm, Xdot)
        qddot = np.einsum("kij,kj->ki", Jm, Xddot) + np.einsum("kij,kj->ki", Jd, Xdot)
        JmT_pinv = self._jmt_pinv(Jm)
        R = np.einsum("...ik,...jk->...ij", JmT_pinv, Jm)
        Y = self._regressor_columns(JmT_pinv, R, qddot, Xddot)
        Yg = self._regressor_columns(JmT_pinv, R, np.zeros_like(q), np.zeros_like(X))
        Ya = self._regressor_columns(JmT_pinv, R, qdot, Xdot) - Yg
        return q, qdot, qddot, Jm, Y, R, Yg, Ya

    def friction_regressor(self, X, Xdot, smoothing_m_s: float) -> np.ndarray:
        """Y_f (..., n, 2), the friction columns beside eq. 19's regressor: Y_f (b, F_c) is the
        force of viscous (b, N s/m) and smoothed Coulomb (F_c, N) friction on every joint at the
        joint velocity J_m Xdot (:func:`friction_columns`).  A layout whose joints feel friction
        otherwise overrides this."""
        return friction_columns(self.joint_velocity(X, Xdot), smoothing_m_s)

    @staticmethod
    def _jmt_pinv(Jm: np.ndarray) -> np.ndarray:
        """(J_m^T)^+ = J_m (J_m^T J_m)^-1, batched."""
        JtJ = np.einsum("...ki,...kj->...ij", Jm, Jm)
        return np.swapaxes(np.linalg.solve(JtJ, np.swapaxes(Jm, -1, -2)), -1, -2)

    def projector(self, X: np.ndarray) -> np.ndarray:
        """R = (J_m^T)^+ J_m^T (eq. 23), (..., n, n): symmetric, idempotent, J_m^T R = J_m^T."""
        Jm = self.inverse_jacobian(X)
        return np.einsum("...ik,...jk->...ij", self._jmt_pinv(Jm), Jm)

    def joint_to_cartesian_error(self, X: np.ndarray, e_q: np.ndarray) -> np.ndarray:
        """e_c = J_m^+ e_q (eq. 25), batched."""
        Jm = self.inverse_jacobian(X)
        JtJ = np.einsum("...ki,...kj->...ij", Jm, Jm)
        return np.linalg.solve(JtJ, np.einsum("...ki,...k->...i", Jm, e_q)[..., None])[..., 0]

    # ------------------------------------------------------------ workspace
    @abstractmethod
    def pose_violations(self, X: np.ndarray) -> list[tuple[str, str]]:
        """Every limit the pose breaks, as (limit name, sentence); empty when the pose is fine."""

    def first_violation(self, Xs: np.ndarray) -> tuple[int, str, str] | None:
        """(sample index, limit, sentence) of the first pose of Xs (N, 4) that breaks a limit, or
        None: :meth:`pose_violations` pose by pose (a layout checks them at once where it can)."""
        for k, X in enumerate(np.asarray(Xs, dtype=float)):
            v = self.pose_violations(X)
            if v:
                return k, v[0][0], v[0][1]
        return None

    def check_pose(self, X: np.ndarray) -> None:
        """Raise WorkspaceError naming the first limit the pose breaks."""
        v = self.pose_violations(X)
        if v:
            limit, message = v[0]
            raise WorkspaceError(message, limit)
