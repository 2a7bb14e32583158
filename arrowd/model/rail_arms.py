"""Rail-and-arm layout (ARROW): carriages on rails parallel to x, fixed-length arms to the platform.

Chain i: carriage at A_i = (q_i, y_i, z_i), platform point B_i = p + Rz(theta) b_i, constraint
|B_i - A_i| = L_i, so q_i = B_ix - s_i sqrt(L_i^2 - (B_iy - y_i)^2 - (B_iz - z_i)^2) (docs/GEOMETRY.md).
Differentiating gives J_q qdot = J_x Xdot (eq. 3) with J_q = diag(d_x) and
J_x rows [d_x, d_y, d_z, d . (dRz/dtheta b_i)], d = B_i - A_i.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from arrowd.errors import KinematicsError
from arrowd.model.base import RobotModel

if TYPE_CHECKING:       # the type only: arrowd.config builds models (its checks), never the reverse
    from arrowd.config.robot import RobotConfig


#: the per-sample terms in the order of ``trajectory_terms`` (and JointTrajectory's names)
_TERM_NAMES = ("q", "qdot", "qddot", "Jm", "Y", "R", "Yg", "Ya")


class RailArmsModel(RobotModel):
    def __init__(self, cfg: RobotConfig):
        self.config = cfg
        ch = cfg.chains
        self.n_joints = len(ch)
        self.gravity = cfg.gravity_m_s2
        self.rail_y = np.array([c.rail_y_m for c in ch])
        self.rail_z = np.array([c.rail_z_m for c in ch])
        self.attach = np.array([c.attach_m for c in ch])          # (n, 3) b_i
        self.length = np.array([c.length_m for c in ch])
        self.branch = np.array([float(c.branch) for c in ch])
        simple = np.array([c.arm == "simple" for c in ch], dtype=float)
        self.joint_mass_masks = np.stack([simple, 1.0 - simple])
        m = cfg.masses
        arm_mass = np.where(simple > 0, m.simple_arm_kg, m.parallelogram_kg)
        r2 = self.attach[:, 0] ** 2 + self.attach[:, 1] ** 2
        # hypothesis 2: half of each arm at its carriage, half at the platform point
        self.theta_true = np.array([
            m.carriage_kg + m.simple_arm_kg / 2,
            m.carriage_kg + m.parallelogram_kg / 2,
            m.platform_kg + float(np.sum(arm_mass / 2)),
            m.platform_inertia_kg_m2 + float(np.sum(arm_mass / 2 * r2)),
        ])
        self.home_pose = np.array(cfg.home_pose, dtype=float)
        ws = cfg.workspace
        self.box_low = np.array([ws.x_m[0], ws.y_m[0], ws.z_m[0], ws.theta_rad[0]])
        self.box_high = np.array([ws.x_m[1], ws.y_m[1], ws.z_m[1], ws.theta_rad[1]])
        self.max_condition = ws.max_condition
        self.rail_travel = cfg.rail_travel_m
        self.min_gap = cfg.carriage_min_gap_m
        # neighbours along each rail, in the order they have at the home pose
        q0 = self.inverse_kinematics(self.home_pose)
        pairs = []
        for rail in dict.fromkeys(c.rail for c in ch):
            idx = [i for i, c in enumerate(ch) if c.rail == rail]
            idx.sort(key=lambda i: q0[i])
            pairs += list(zip(idx[:-1], idx[1:]))
        #: (k, 2) joint indices (behind, ahead) of neighbouring carriages on the same rail
        self.neighbour_pairs = np.array(pairs, dtype=int).reshape(-1, 2)

    # ------------------------------------------------------------ geometry helpers
    def _rotated(self, theta):
        """Rz(theta) b_i and its first and second theta-derivatives, each (..., n, 3)."""
        c = np.cos(theta)[..., None]
        s = np.sin(theta)[..., None]
        bx, by, bz = self.attach[:, 0], self.attach[:, 1], self.attach[:, 2]
        shape = np.shape(theta) + (self.n_joints, 3)
        rb = np.empty(shape)
        rb[..., 0] = c * bx - s * by
        rb[..., 1] = s * bx + c * by
        rb[..., 2] = bz
        drb = np.zeros(shape)
        drb[..., 0] = -s * bx - c * by
        drb[..., 1] = c * bx - s * by
        ddrb = np.zeros(shape)
        ddrb[..., 0] = -rb[..., 0]
        ddrb[..., 1] = -rb[..., 1]
        return rb, drb, ddrb

    def _arms(self, X):
        """(q, d, dRz b, ddRz b): joint positions and arm vectors d = B - A, (..., n, 3)."""
        X = np.asarray(X, dtype=float)
        if X.shape[-1] != 4:
            raise ValueError(f"a pose has 4 components (x, y, z, theta), got shape {X.shape}")
        rb, drb, ddrb = self._rotated(X[..., 3])
        B = X[..., None, :3] + rb
        dy = B[..., 1] - self.rail_y
        dz = B[..., 2] - self.rail_z
        rad = self.length ** 2 - dy ** 2 - dz ** 2
        if np.any(rad <= 0.0):
            bad = np.argwhere(rad <= 0.0)[0]
            raise KinematicsError(f"arm {bad[-1] + 1} cannot reach pose {np.asarray(X)[tuple(bad[:-1])]}"
                                  f" (it is {np.sqrt(dy ** 2 + dz ** 2)[tuple(bad)]:.4f} m from its rail,"
                                  f" longer than L = {self.length[bad[-1]]} m)")
        dx = self.branch * np.sqrt(rad)
        q = B[..., 0] - dx
        d = np.stack([dx, dy, dz], axis=-1)
        return q, d, drb, ddrb

    # ------------------------------------------------------------ kinematics
    def inverse_kinematics(self, X):
        return self._arms(X)[0]

    def _jx_rows(self, d, drb):
        w = np.empty(d.shape[:-1] + (4,))
        w[..., :3] = d
        w[..., 3] = np.einsum("...k,...k->...", d, drb)
        return w

    def jacobians(self, X):
        _, d, drb, _ = self._arms(X)
        Jx = self._jx_rows(d, drb)
        Jq = d[..., 0, None] * np.eye(self.n_joints)
        return Jq, Jx

    def inverse_jacobian(self, X):
        _, d, drb, _ = self._arms(X)
        return self._jx_rows(d, drb) / d[..., 0, None]

    def inverse_jacobian_dot(self, X, Xdot):
        _, d, drb, ddrb = self._arms(X)
        Xdot = np.asarray(Xdot, dtype=float)
        w = self._jx_rows(d, drb)
        dx = d[..., 0, None]
        Jm = w / dx
        qdot = np.einsum("...ij,...j->...i", Jm, Xdot)
        thd = Xdot[..., 3, None, None]
        dd = Xdot[..., None, :3] + drb * thd                    # Bdot
        dd[..., 0] -= qdot                                      # - Adot
        wd = np.empty_like(w)
        wd[..., :3] = dd
        wd[..., 3] = (np.einsum("...k,...k->...", dd, drb)
                      + np.einsum("...k,...k->...", d, ddrb) * thd[..., 0])
        return wd / dx - w * (dd[..., 0, None] / dx ** 2)

    def compiled_trajectory_terms(self, X, Xdot, Xddot, *, check_condition: bool = True,
                                  regressor_only: bool = False, out: dict | None = None):
        """:meth:`trajectory_terms` by the compiled kernel (:mod:`arrowd.model.kernels`), with the
        first sample that breaks a workspace limit (or -1): ``(first, terms)``, the terms of a bad
        sample left undefined; ``check_condition`` False skips cond(J_m) (poses checked before).

        ``regressor_only``: only Y is kept (``terms[4]``; the others are one row of scratch each,
        which the kernel sees as N rows of stride 0: it reads a sample's terms within that sample
        only), so a check that needs the regressor at other derivatives
        (``arrowd.trajectory.check.sampled_reference``) does not allocate and write the other 80 %
        of the terms.  ``out``: arrays (at least N rows, C-contiguous) to write the terms into, by
        the names of :class:`arrowd.trajectory.JointTrajectory` (a ring slot: the block prepared in
        place).  The trajectory's preparation uses this wherever the model has it
        (:func:`arrowd.trajectory.joint_trajectory`)."""
        from arrowd.model.kernels import rail_arms_terms  # numba (heavy): only when used

        X = np.ascontiguousarray(X, dtype=float)
        Xdot = np.ascontiguousarray(Xdot, dtype=float)
        Xddot = np.ascontiguousarray(Xddot, dtype=float)
        N, n = X.shape[0], self.n_joints
        if out is not None:
            q, qdot, qddot, Jm, Y, R, Yg, Ya = (out[name][:N] for name in _TERM_NAMES)
        else:
            if regressor_only:
                def scratch(*shape):
                    row = np.empty((1,) + shape)
                    return np.lib.stride_tricks.as_strided(row, (N,) + shape, (0,) + row.strides[1:],
                                                           writeable=True)
            else:
                def scratch(*shape):
                    return np.empty((N,) + shape)
            q, qdot, qddot = scratch(n), scratch(n), scratch(n)
            Jm, Yg, Ya, R = scratch(n, 4), scratch(n, 4), scratch(n, 4), scratch(n, n)
            Y = np.empty((N, n, 4))
        bad = np.empty(N, dtype=np.uint8)
        S, P = self.joint_mass_masks
        lo, hi = self.rail_travel
        first = rail_arms_terms(X, Xdot, Xddot, self.rail_y, self.rail_z, self.attach, self.length,
                                self.branch, np.ascontiguousarray(S), np.ascontiguousarray(P),
                                float(self.gravity), self.box_low, self.box_high,
                                float(self.max_condition) if check_condition else 0.0,
                                float(lo), float(hi), self.neighbour_pairs, float(self.min_gap),
                                q, qdot, qddot, Jm, Y, R, Yg, Ya, bad)
        return int(first), (q, qdot, qddot, Jm, Y, R, Yg, Ya)

    # ------------------------------------------------------------ workspace
    def pose_violations(self, X):
        X = np.asarray(X, dtype=float)
        out: list[tuple[str, str]] = []
        names = ("x", "y", "z", "theta")
        for k in range(4):
            lo, hi = self.box_low[k], self.box_high[k]
            if not lo <= X[k] <= hi:
                unit = "rad" if k == 3 else "m"
                out.append((f"box.{names[k]}", f"pose {names[k]} = {X[k]:.6g} {unit} is outside the "
                                               f"workspace [{lo:.6g}, {hi:.6g}] {unit}"))
        try:
            q, d, drb, _ = self._arms(X)
        except KinematicsError as exc:
            out.append(("reach", str(exc)))
            return out
        Jm = self._jx_rows(d, drb) / d[..., 0, None]
        cond = np.linalg.cond(Jm)
        if not cond <= self.max_condition:
            out.append(("condition", f"cond(J_m) = {cond:.4g} exceeds {self.max_condition:.4g}: "
                                     f"too close to a singularity"))
        lo, hi = self.rail_travel
        for i in range(self.n_joints):
            if not lo <= q[i] <= hi:
                out.append(("rail_travel", f"carriage {i + 1} at q = {q[i]:.6g} m is outside its rail "
                                           f"travel [{lo:.6g}, {hi:.6g}] m"))
        for a, b in self.neighbour_pairs:
            gap = q[b] - q[a]
            if gap <= 0:
                out.append(("carriage_order", f"carriages {a + 1} and {b + 1} would swap their order "
                                              f"on the rail (q{a + 1} = {q[a]:.6g}, q{b + 1} = {q[b]:.6g} m)"))
            elif gap < self.min_gap:
                out.append(("carriage_gap", f"carriages {a + 1} and {b + 1} are {gap:.4f} m apart, "
                                            f"less than the minimum {self.min_gap:.4f} m"))
        return out

    def first_violation(self, Xs: np.ndarray) -> tuple[int, str, str] | None:
        """Check a whole trajectory (N, 4) at once; (sample index, limit, sentence) of the first bad
        sample, or None."""
        Xs = np.asarray(Xs, dtype=float)
        bad = np.any((Xs < self.box_low) | (Xs > self.box_high), axis=1)
        B_yz = Xs[:, None, 1:3] + self._rotated(Xs[:, 3])[0][..., 1:3]
        rad = self.length ** 2 - (B_yz[..., 0] - self.rail_y) ** 2 - (B_yz[..., 1] - self.rail_z) ** 2
        bad |= np.any(rad <= 0, axis=1)
        ok = ~bad
        if np.any(ok):
            q, d, drb, _ = self._arms(Xs[ok])
            Jm = self._jx_rows(d, drb) / d[..., 0, None]
            sv = np.linalg.svd(Jm, compute_uv=False)
            sub = sv[:, 0] / sv[:, -1] > self.max_condition
            lo, hi = self.rail_travel
            sub |= np.any((q < lo) | (q > hi), axis=1)
            gaps = q[:, self.neighbour_pairs[:, 1]] - q[:, self.neighbour_pairs[:, 0]]
            sub |= np.any(gaps < self.min_gap, axis=1)
            bad[np.flatnonzero(ok)[sub]] = True
        if not np.any(bad):
            return None
        i = int(np.argmax(bad))
        limit, message = self.pose_violations(Xs[i])[0]
        return i, limit, message
