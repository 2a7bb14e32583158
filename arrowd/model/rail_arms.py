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
from arrowd.model.base import TERM_NAMES, RobotModel
from arrowd.model.limits import CARRIAGE_GAP, CARRIAGE_ORDER, LIMIT_NAMES, first_code, slot_count

if TYPE_CHECKING:       # the type only: arrowd.config builds models (its checks), never the reverse
    from arrowd.config.robot import RobotConfig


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
            raise KinematicsError(self._unreachable(bad[-1], np.asarray(X)[tuple(bad[:-1])],
                                                    np.sqrt(dy ** 2 + dz ** 2)[tuple(bad)]))
        dx = self.branch * np.sqrt(rad)
        q = B[..., 0] - dx
        d = np.stack([dx, dy, dz], axis=-1)
        return q, d, drb, ddrb

    def _unreachable(self, i, X, distance) -> str:
        """The sentence of arm i that cannot reach pose X, ``distance`` from its rail."""
        return (f"arm {i + 1} cannot reach pose {X} (it is {distance:.4f} m from its rail, longer "
                f"than L = {self.length[i]} m)")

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

    def trajectory_terms(self, X, Xdot, Xddot, *, out: dict | None = None,
                         check_condition: bool = True, regressor_only: bool = False):
        """The terms of a desired motion and its workspace check in one pass of the compiled kernel
        (:func:`arrowd.model.kernels.rail_arms_terms`): see :meth:`RobotModel.trajectory_terms`
        for what is returned.  The terms of a sample that breaks a limit are its own where they are
        defined (NaN where it is unreachable or singular).

        ``regressor_only``: only Y is kept (``terms[4]``; the others are one row of scratch each,
        which the kernel sees as N rows of stride 0: it reads a sample's terms within that sample
        only), so a check that needs the regressor at other derivatives
        (``arrowd.trajectory.check.sampled_reference``) does not allocate and write the other 80 %
        of the terms.  ``out``: arrays (at least N rows, C-contiguous) to write the terms into, by
        the names of :class:`arrowd.trajectory.JointTrajectory` (a ring slot: the block prepared in
        place).  The kernel has two signatures, all terms (``out`` or new arrays) and the regressor
        only, whatever the caller's arrays (read-only poses are copied)."""
        first, limits, terms = self._evaluate(X, Xdot, Xddot, out=out, check_condition=check_condition,
                                              regressor_only=regressor_only)
        limit = LIMIT_NAMES[first_code(limits[first])] if first >= 0 else None
        return first, limit, terms

    def _evaluate(self, X, Xdot, Xddot, *, out=None, check_condition=True, regressor_only=False):
        """(first bad sample or -1, the rows of codes (N, slots), the terms) by the kernel."""
        from arrowd.model.kernels import terms_kernel  # numba (heavy): only when used

        X, Xdot, Xddot = (_kernel_input(a) for a in (X, Xdot, Xddot))
        if X.ndim != 2 or X.shape[1] != 4:
            raise ValueError(f"a pose has 4 components (x, y, z, theta), got shape {X.shape}")
        N, n = X.shape[0], self.n_joints
        if out is not None:
            q, qdot, qddot, Jm, Y, R, Yg, Ya = (out[name][:N] for name in TERM_NAMES)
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
        limits = np.empty((N, slot_count(n, len(self.neighbour_pairs))), dtype=np.uint8)
        S, P = self.joint_mass_masks
        lo, hi = self.rail_travel
        first = terms_kernel()(X, Xdot, Xddot, self.rail_y, self.rail_z, self.attach, self.length,
                               self.branch, np.ascontiguousarray(S), np.ascontiguousarray(P),
                               float(self.gravity), self.box_low, self.box_high,
                               float(self.max_condition) if check_condition else 0.0,
                               float(lo), float(hi), self.neighbour_pairs, float(self.min_gap),
                               q, qdot, qddot, Jm, Y, R, Yg, Ya, limits)
        return int(first), limits, (q, qdot, qddot, Jm, Y, R, Yg, Ya)

    # ------------------------------------------------------------ workspace
    def pose_violations(self, X):
        """Every limit the pose breaks, as the kernel decides them (one sample), each with its
        sentence built from the pose's values: the box's axes, the first arm that cannot reach
        (then nothing else: the rest needs q), the condition of J_m, each carriage outside its
        travel, each pair of neighbours swapped or too close."""
        X = np.asarray(X, dtype=float)
        if X.shape != (4,):
            raise ValueError(f"a pose has 4 components (x, y, z, theta), got shape {X.shape}")
        zero = np.zeros((1, 4))
        _, limits, terms = self._evaluate(X[None], zero, zero)
        codes, q, Jm = limits[0], terms[0][0], terms[3][0]
        n = self.n_joints
        out: list[tuple[str, str]] = []
        names = ("x", "y", "z", "theta")
        for k in range(4):
            if codes[k]:
                lo, hi = self.box_low[k], self.box_high[k]
                unit = "rad" if k == 3 else "m"
                out.append((f"box.{names[k]}", f"pose {names[k]} = {X[k]:.6g} {unit} is outside the "
                                               f"workspace [{lo:.6g}, {hi:.6g}] {unit}"))
        for i in range(n):
            if codes[4 + i]:
                rb = self._rotated(X[..., 3])[0]
                dy = X[1] + rb[i, 1] - self.rail_y[i]
                dz = X[2] + rb[i, 2] - self.rail_z[i]
                out.append(("reach", self._unreachable(i, X, np.sqrt(dy ** 2 + dz ** 2))))
                return out
        if codes[4 + n]:
            cond = np.linalg.cond(Jm)
            out.append(("condition", f"cond(J_m) = {cond:.4g} exceeds {self.max_condition:.4g}: "
                                     f"too close to a singularity"))
        lo, hi = self.rail_travel
        for i in range(n):
            if codes[5 + n + i]:
                out.append(("rail_travel", f"carriage {i + 1} at q = {q[i]:.6g} m is outside its rail "
                                           f"travel [{lo:.6g}, {hi:.6g}] m"))
        for p, (a, b) in enumerate(self.neighbour_pairs):
            code = codes[5 + 2 * n + p]
            if code == CARRIAGE_ORDER:
                out.append(("carriage_order", f"carriages {a + 1} and {b + 1} would swap their order "
                                              f"on the rail (q{a + 1} = {q[a]:.6g}, q{b + 1} = {q[b]:.6g} m)"))
            elif code == CARRIAGE_GAP:
                out.append(("carriage_gap", f"carriages {a + 1} and {b + 1} are {q[b] - q[a]:.4f} m apart, "
                                            f"less than the minimum {self.min_gap:.4f} m"))
        return out

    def first_violation(self, Xs: np.ndarray) -> tuple[int, str, str] | None:
        """Check poses (N, 4) at once by the kernel; (sample index, limit, sentence) of the first
        bad one, or None."""
        Xs = np.asarray(Xs, dtype=float)
        if Xs.shape[0] == 0:
            return None
        zeros = np.zeros_like(Xs)
        first, _, _ = self._evaluate(Xs, zeros, zeros, regressor_only=True)
        if first < 0:
            return None
        limit, message = self.pose_violations(Xs[first])[0]
        return first, limit, message


def _kernel_input(a) -> np.ndarray:
    """A C-contiguous, writable float array of ``a`` (the kernel's one type for its inputs)."""
    a = np.ascontiguousarray(a, dtype=float)
    return a if a.flags.writeable else a.copy()
