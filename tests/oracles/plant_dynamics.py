"""The plant's dynamics as numpy (the reference): what ``sim_plant.kernels`` computes, written out.

:class:`PlantDynamicsOracle` is a :class:`sim_plant.dynamics.RobotPlant` (the same construction:
seed, offsets, home switches, masses) that steps on its own arrays instead of the kernels' state:
``fused=False`` the numpy RK4 stages (:meth:`_kin`, :meth:`_accel`: ``J_m``, the mass matrix and
``numpy.linalg.solve``), ``fused=True`` the same formulas as one scalar loop over the joints with a
hand-written Cholesky (:meth:`_stage`, the kernels' order of operations).  The tests hold the
kernels to these (to rounding; the encoder counts exactly) and these to the model's
``forward_dynamics``.  Only a reference: nothing in the product uses it.
"""

from __future__ import annotations

import math

import numpy as np

from sim_plant.dynamics import RobotPlant


class PlantDynamicsOracle(RobotPlant):
    """:class:`RobotPlant` stepped with numpy (``fused`` False) or scalar Python (True)."""

    def __init__(self, model, cfg=None, dt: float = 2e-4, seed: int | None = None, X0=None,
                 fused: bool = True):
        self._fused = fused
        self._ry, self._rz = model.rail_y, model.rail_z
        self._bx, self._by, self._bz = (np.array(model.attach[:, k]) for k in range(3))
        self._L2 = model.length ** 2
        self._br = model.branch
        super().__init__(model, cfg, dt, seed, X0)
        n = self.n
        self._g_list = [float(v) for v in self._g_vec]
        self.X, self.Xdot = self.X.copy(), self.Xdot.copy()   # its own arrays, not the kernels' views
        self.force_act_n = np.zeros(n)
        self.force_cmd_n = np.zeros(n)
        self.encoder_offsets_m = self.encoder_offsets_m.copy()
        self._brake_pos = np.full(n, np.nan)  # engage positions; NaN where released
        self._braked = np.zeros(n, dtype=bool)
        self._brake_scale = np.ones(n)        # saturation of each brake in brake_force_n (a jam: more)
        self._update_joint_state()

    def _set_masses(self) -> None:
        super()._set_masses()
        self._ma_list = [float(v) for v in self._ma]
        self._mp_list = [float(v) for v in self._mp]

    def compiled_step_ready(self) -> bool:
        return False

    def compiled_sample_ready(self) -> bool:
        return False

    def jam(self, i: int, force_n: float) -> None:
        self._brake_pos[i] = self.q[i]
        self._braked[i] = True
        self._brake_scale[i] = float(force_n) / self.cfg.brake_force_n

    # ------------------------------------------------------------------ kinematics and dynamics
    def _kin(self, X, Xdot):
        """(q, qdot, Jm (n,4), Jdot_m Xdot (n,)) for the rail-and-arm layout, lean."""
        th = X[3]
        c, s = math.cos(th), math.sin(th)
        bx, by = self._bx, self._by
        rbx = c * bx - s * by
        rby = s * bx + c * by
        dy = (X[1] - self._ry) + rby
        dz = (X[2] - self._rz) + self._bz
        dx = self._br * np.sqrt(self._L2 - dy * dy - dz * dz)
        q = X[0] + rbx - dx
        # dRz/dtheta b = (-rby, rbx, 0); d2Rz/dtheta2 b = (-rbx, -rby, 0)
        w3 = dy * rbx - dx * rby
        inv = 1.0 / dx
        Jm = np.empty((self.n, 4))
        Jm[:, 0] = 1.0
        Jm[:, 1] = dy * inv
        Jm[:, 2] = dz * inv
        Jm[:, 3] = w3 * inv
        qdot = Jm @ Xdot
        thd = Xdot[3]
        ddx = Xdot[0] - rby * thd - qdot
        ddy = Xdot[1] + rbx * thd
        ddz = Xdot[2]
        wd3 = ddx * -rby + ddy * rbx - (dx * rbx + dy * rby) * thd
        # Jdot = wd / dx - w ddx / dx^2 ; (Jdot Xdot)_i
        wdX = ddx * Xdot[0] + ddy * Xdot[1] + ddz * Xdot[2] + wd3 * thd
        wX = dx * Xdot[0] + dy * Xdot[1] + dz * Xdot[2] + w3 * thd
        jdx = (wdX - wX * ddx * inv) * inv
        return q, qdot, Jm, jdx

    def _accel(self, X, Xdot, f_motor):
        """Xddot and (q, qdot) for the motor force f_motor (n,) plus friction, ripple and brakes."""
        cfg = self.cfg
        q, qdot, Jm, jdx = self._kin(X, Xdot)
        f = f_motor.copy()
        if cfg.viscous_enabled:
            f -= cfg.viscous_n_s_per_m * qdot
        if cfg.coulomb_enabled:
            f -= cfg.coulomb_force_n * np.tanh(qdot / cfg.coulomb_smoothing_m_s)
        if cfg.ripple_enabled:
            f += cfg.ripple_amplitude_n * np.sin((2.0 * math.pi / cfg.ripple_period_m) * q)
        if self._braked.any():
            fb = -cfg.brake_stiffness_n_per_m * (q - self._brake_pos) - cfg.brake_damping_n_s_per_m * qdot
            fbm = cfg.brake_force_n * self._brake_scale
            fb = np.clip(fb, -fbm, fbm)
            f += np.where(self._braked, fb, 0.0)
        ma = self._ma
        W = (Jm.T * ma) @ Jm
        W[np.diag_indices(4)] += self._mp
        rhs = Jm.T @ (f - ma * jdx) + self._mp[2] * self._g_vec
        return np.linalg.solve(W, rhs)

    def _stage(self, X, V, fm, ef, joint_out=None):
        """Xddot (4-tuple) for the rail-and-arm layout: :meth:`_kin` and :meth:`_accel` fused into
        one scalar loop over the joints (same formulas; floats, no temporary arrays).

        :param X, V: pose and velocity, sequences of 4 floats
        :param fm: motor force per joint (sequence of n floats)
        :param ef: effects ``(cv, fc, inv_vc, ar, kr, braked, brake_pos, kb, db, fbmax)``; cv, fc, ar
            are 0.0 where an effect is off; braked a sequence of bools or None; fbmax per joint
        :param joint_out: when a list, (q, qdot) of every joint are appended to it
        """
        x, y, z, th = X
        v0, v1, v2, v3 = V
        c, s = math.cos(th), math.sin(th)
        cv, fc, ivc, ar, kr, braked, bpos, kb, db, fbmax = ef
        tanh, sin, sqrt = math.tanh, math.sin, math.sqrt
        w00 = w01 = w02 = w03 = w11 = w12 = w13 = w22 = w23 = w33 = 0.0
        r0 = r1 = r2 = r3 = 0.0
        i = 0
        for (bx, by, bz, ry, rz, L2, br), ma in zip(self._joints, self._ma_list):
            rbx = c * bx - s * by
            rby = s * bx + c * by
            dy = (y - ry) + rby
            dz = (z - rz) + bz
            rad = L2 - dy * dy - dz * dz
            dx = br * (sqrt(rad) if rad >= 0.0 else math.nan)
            q = x + rbx - dx
            w3 = dy * rbx - dx * rby
            inv = 1.0 / dx
            j1 = dy * inv
            j2 = dz * inv
            j3 = w3 * inv
            qd = v0 + j1 * v1 + j2 * v2 + j3 * v3
            ddx = v0 - rby * v3 - qd
            ddy = v1 + rbx * v3
            wd3 = ddx * -rby + ddy * rbx - (dx * rbx + dy * rby) * v3
            wdX = ddx * v0 + ddy * v1 + v2 * v2 + wd3 * v3
            wX = dx * v0 + dy * v1 + dz * v2 + w3 * v3
            jdx = (wdX - wX * ddx * inv) * inv
            f = fm[i]
            if cv:
                f -= cv * qd
            if fc:
                f -= fc * tanh(qd * ivc)
            if ar:
                f += ar * sin(kr * q)
            if braked is not None and braked[i]:
                fb = -kb * (q - bpos[i]) - db * qd
                fbm = fbmax[i]
                f += fbm if fb > fbm else (-fbm if fb < -fbm else fb)
            if joint_out is not None:
                joint_out.append((q, qd))
            g = f - ma * jdx
            r0 += g
            r1 += j1 * g
            r2 += j2 * g
            r3 += j3 * g
            m1, m2, m3 = ma * j1, ma * j2, ma * j3
            w00 += ma
            w01 += m1
            w02 += m2
            w03 += m3
            w11 += m1 * j1
            w12 += m1 * j2
            w13 += m1 * j3
            w22 += m2 * j2
            w23 += m2 * j3
            w33 += m3 * j3
            i += 1
        mp0, mp1, mp2, mp3 = self._mp_list
        w00 += mp0
        w11 += mp1
        w22 += mp2
        w33 += mp3
        g0, g1, g2, g3 = self._g_list
        r0 += mp2 * g0
        r1 += mp2 * g1
        r2 += mp2 * g2
        r3 += mp2 * g3
        # Cholesky W = L L^T (W is a mass matrix: symmetric positive definite)
        l00 = sqrt(w00)
        l10 = w01 / l00
        l20 = w02 / l00
        l30 = w03 / l00
        l11 = sqrt(w11 - l10 * l10)
        l21 = (w12 - l20 * l10) / l11
        l31 = (w13 - l30 * l10) / l11
        l22 = sqrt(w22 - l20 * l20 - l21 * l21)
        l32 = (w23 - l30 * l20 - l31 * l21) / l22
        l33 = sqrt(w33 - l30 * l30 - l31 * l31 - l32 * l32)
        y0 = r0 / l00
        y1 = (r1 - l10 * y0) / l11
        y2 = (r2 - l20 * y0 - l21 * y1) / l22
        y3 = (r3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
        a3 = y3 / l33
        a2 = (y2 - l32 * a3) / l22
        a1 = (y1 - l21 * a2 - l31 * a3) / l11
        a0 = (y0 - l10 * a1 - l20 * a2 - l30 * a3) / l00
        return a0, a1, a2, a3

    def _effects(self):
        """The effect constants of :meth:`_stage` for the current configuration and brakes."""
        cfg = self.cfg
        braked = self._braked.tolist() if self._braked.any() else None
        return (cfg.viscous_n_s_per_m if cfg.viscous_enabled else 0.0,
                cfg.coulomb_force_n if cfg.coulomb_enabled else 0.0,
                1.0 / cfg.coulomb_smoothing_m_s if cfg.coulomb_enabled else 0.0,
                cfg.ripple_amplitude_n if cfg.ripple_enabled else 0.0,
                2.0 * math.pi / cfg.ripple_period_m if cfg.ripple_enabled else 0.0,
                braked, self._brake_pos.tolist() if braked is not None else None,
                cfg.brake_stiffness_n_per_m, cfg.brake_damping_n_s_per_m,
                (cfg.brake_force_n * self._brake_scale).tolist())

    def _update_joint_state(self) -> None:
        if self._fused:
            x, y, z, th = self.X.tolist()
            v0, v1, v2, v3 = self.Xdot.tolist()
            c, s = math.cos(th), math.sin(th)
            q, qd = [], []
            for bx, by, bz, ry, rz, L2, br in self._joints:
                rbx = c * bx - s * by
                rby = s * bx + c * by
                dy = (y - ry) + rby
                dz = (z - rz) + bz
                rad = L2 - dy * dy - dz * dz
                dx = br * (math.sqrt(rad) if rad >= 0.0 else math.nan)
                inv = 1.0 / dx
                q.append(x + rbx - dx)
                qd.append(v0 + dy * inv * v1 + dz * inv * v2 + (dy * rbx - dx * rby) * inv * v3)
            self.q, self.qdot = np.array(q), np.array(qd)
        else:
            self.q, self.qdot, _, _ = self._kin(self.X, self.Xdot)

    # ------------------------------------------------------------------ stepping
    def step(self, force_n: np.ndarray, brakes: np.ndarray | None = None) -> None:
        """Advance by dt with the commanded motor forces (N, held constant over the step).

        :param brakes: bool (n,), True where a drive is not enabled and its brake holds the carriage:
            that drive produces no force, and a spring-damper toward the position where the brake
            engaged (saturating at ``cfg.brake_force_n``) holds it, so a fully braked robot stays put.
        """
        cfg = self.cfg
        if self._payload_pending and self.t + 0.5 * self.dt >= cfg.payload_at_s:
            self._payload_pending = False
            self.add_payload(cfg.payload_kg)
        u = np.array(force_n, dtype=float)
        if brakes is not None:
            brakes = np.asarray(brakes, dtype=bool)
            newly = brakes & ~self._braked
            if newly.any():
                self._brake_pos[newly] = self.q[newly]
            self._brake_pos[~brakes] = np.nan
            self._brake_scale[~brakes] = 1.0
            self._braked = brakes.copy()
            u[brakes] = 0.0
        elif self._braked.any():
            self._braked[:] = False
            self._brake_pos[:] = np.nan
        if cfg.quantisation_enabled:
            qn = cfg.force_quantum_n
            u = np.round(u / qn) * qn
        self.force_cmd_n = u
        h = self._h
        if self._fused:
            self._integrate_fast(u)
            return
        for _ in range(cfg.substeps):
            F0 = self.force_act_n
            if cfg.lag_enabled:
                tau = cfg.lag_time_constant_s
                dF = F0 - u
                f1 = u + dF * math.exp(-0.5 * h / tau)
                f2 = u + dF * math.exp(-h / tau)
            else:
                f1 = f2 = u
            X, V = self.X, self.Xdot
            a1 = self._accel(X, V, F0 if cfg.lag_enabled else u)
            k2x = V + 0.5 * h * a1
            a2 = self._accel(X + 0.5 * h * V, k2x, f1)
            k3x = V + 0.5 * h * a2
            a3 = self._accel(X + 0.5 * h * k2x, k3x, f1)
            k4x = V + h * a3
            a4 = self._accel(X + h * k3x, k4x, f2)
            self.X = X + (h / 6.0) * (V + 2.0 * k2x + 2.0 * k3x + k4x)
            self.Xdot = V + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            self.force_act_n = f2
        self.t += self.dt
        self._update_joint_state()

    def _integrate_fast(self, u: np.ndarray) -> None:
        """The substeps of :meth:`step` on floats with :meth:`_stage` (rail-and-arm layout)."""
        cfg = self.cfg
        h = self._h
        ef = self._effects()
        stage = self._stage
        ul = u.tolist()
        F0 = self.force_act_n.tolist()
        X = self.X.tolist()
        V = self.Xdot.tolist()
        lag = cfg.lag_enabled
        if lag:
            tau = cfg.lag_time_constant_s
            e1, e2 = math.exp(-0.5 * h / tau), math.exp(-h / tau)
        hh, h6 = 0.5 * h, h / 6.0
        for _ in range(cfg.substeps):
            if lag:
                f1 = [ui + (fi - ui) * e1 for ui, fi in zip(ul, F0)]
                f2 = [ui + (fi - ui) * e2 for ui, fi in zip(ul, F0)]
                a1 = stage(X, V, F0, ef)
            else:
                f1 = f2 = ul
                a1 = stage(X, V, ul, ef)
            k2 = [v + hh * a for v, a in zip(V, a1)]
            a2 = stage([x + hh * v for x, v in zip(X, V)], k2, f1, ef)
            k3 = [v + hh * a for v, a in zip(V, a2)]
            a3 = stage([x + hh * v for x, v in zip(X, k2)], k3, f1, ef)
            k4 = [v + h * a for v, a in zip(V, a3)]
            a4 = stage([x + h * v for x, v in zip(X, k3)], k4, f2, ef)
            X = [x + h6 * (v + 2.0 * b + 2.0 * c + d) for x, v, b, c, d in zip(X, V, k2, k3, k4)]
            V = [v + h6 * (p + 2.0 * b + 2.0 * c + d) for v, p, b, c, d in zip(V, a1, a2, a3, a4)]
            F0 = f2
        self.X = np.array(X)
        self.Xdot = np.array(V)
        self.force_act_n = np.array(F0, dtype=float)
        self.t += self.dt
        self._update_joint_state()

    # ------------------------------------------------------------------ sensors
    def measured_positions(self) -> np.ndarray:
        """Encoder reading (n,) in m: q (+ noise) + offset, quantised to the resolution."""
        cfg = self.cfg
        q = self.q
        if cfg.encoder_noise_counts > 0.0:
            q = q + self._rng.normal(0.0, cfg.encoder_noise_counts * cfg.encoder_resolution_m, self.n)
        m = q + self.encoder_offsets_m
        if cfg.encoder_quantisation_enabled:
            res = cfg.encoder_resolution_m
            m = np.round(m / res) * res
        return m

    def sample(self) -> tuple[list[float], list[bool], bool]:
        m = self.measured_positions()
        return m.tolist(), self.home_switches().tolist(), bool(np.isfinite(m).all())

    def sample_arrays(self) -> tuple[np.ndarray, np.ndarray, bool]:
        m = self.measured_positions()
        return m, self.home_switches(), bool(np.isfinite(m).all())
