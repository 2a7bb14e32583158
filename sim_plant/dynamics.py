"""The true robot: forward dynamics (paper eq. 4, corrected in docs/GEOMETRY.md) plus unmodelled effects.

The plant integrates the platform state (X, Xdot) with fixed-step RK4 (``cfg.substeps`` RK4 steps per
plant step).  The joint force acting on carriage i during a step is

    f_i = F_i(t) - c_v qdot_i - F_c tanh(qdot_i / v_c) + A_r sin(2 pi q_i / p_r) + brake_i

where F(t) is the current loop's output: a first-order lag (time constant tau) behind the command,
quantised to the drive unit (rated force / 1000) and held over the step.  With the command u held,
F(t0 + s) = u + (F(t0) - u) exp(-s / tau) is evaluated exactly at each RK4 stage time, so the lag
costs no accuracy.  Every effect has a switch in :class:`sim_plant.config.PlantConfig`.

The platform's true masses are the robot model's ``theta_true`` (docs/GEOMETRY.md) plus any payload
(added to m_p, a point mass at the reference point).  For the rail-and-arm layout the kinematics are
evaluated by a lean in-module routine (about 4x faster than the model's general batched methods, and
checked against them by the tests); any other layout falls back to ``model.forward_dynamics``.
``step`` evaluates each RK4 stage of that layout with :meth:`RobotPlant._stage`: the same kinematics,
forces and mass matrix fused into one scalar loop over the joints, the SPD 4x4 system solved by a
hand-written Cholesky (about 3x faster than the numpy routine, whose per-call overhead on 6-vectors
dominates; equal to it to rounding, ``tests/test_perf_equivalence.py``).

Encoder: ``measured_positions()`` returns q + offset (+ Gaussian noise in counts), quantised to the
resolution.  Velocity is not measured: controllers difference the quantised position.

Deterministic for a given seed: the only randomness (offsets, noise) comes from one
``numpy.random.Generator`` seeded at construction.

``RobotPlant(..., compiled=True)`` steps the rail-and-arm layout with the numba kernels of
:mod:`sim_plant.kernels` (one call per step, the same formulas as ``_stage``; equal to the Python
paths to rounding, ``tests/test_perf_equivalence.py``).  Then ``X``, ``Xdot``, ``q``, ``qdot``,
``force_act_n`` and ``force_cmd_n`` are views of one state array, updated in place by each step
(an attribute rebound from outside is copied back in before the next step).
"""

from __future__ import annotations

import math

import numpy as np

from sim_plant.config import PlantConfig


class PlantDiverged(RuntimeError):
    """The plant's state is no longer finite (a robot that ran away under its commands)."""


def diverged(plant) -> PlantDiverged:
    """The error for a plant whose state is no longer finite."""
    return PlantDiverged(f"the simulated robot diverged at t = {plant.t:.4f} s (pose "
                         f"{np.array2string(np.asarray(plant.X), precision=4)}): it ran away under the "
                         f"commanded forces; restart the plant")


def warm_up() -> None:
    """Compile (or load from numba's cache) the plant's kernels now, not inside a step."""
    from sim_plant import kernels

    kernels.warm_up()


class RobotPlant:
    """The true robot: integrates eq. 4 with true masses plus unmodelled effects (fixed step,
    deterministic per seed).

    :param model: a :class:`arrowd.model.RobotModel` (geometry and true masses)
    :param cfg: the plant's effects (:class:`PlantConfig`; ``PlantConfig()`` for docs/PAPER.md's defaults)
    :param dt: plant step in s (one controller period)
    :param seed: overrides ``cfg.seed`` when given
    :param X0: initial pose (4,); default ``cfg.initial_pose`` or the model's home pose.  The robot
        starts at rest with zero motor force.
    :param compiled: step with the numba kernels (rail-and-arm layout only; any other layout keeps
        the numpy path).  The kernels are compiled (or loaded from cache) here.
    """

    def __init__(self, model, cfg: PlantConfig | None = None, dt: float = 2e-4, seed: int | None = None,
                 X0=None, compiled: bool = False):
        self.model = model
        self.cfg = cfg = PlantConfig() if cfg is None else cfg
        self.dt = float(dt)
        self.t = 0.0
        self.n = n = model.n_joints
        self._rng = np.random.default_rng(cfg.seed if seed is None else seed)
        if X0 is None:
            X0 = cfg.initial_pose if cfg.initial_pose is not None else model.home_pose
        self.X = np.array(X0, dtype=float)
        self.Xdot = np.zeros(4)
        self.theta = np.array(model.theta_true, dtype=float)
        self._set_masses()
        self.force_act_n = np.zeros(n)        #: current-loop output (force acting), N
        self.force_cmd_n = np.zeros(n)        #: last command after quantisation, N
        if cfg.encoder_offsets_m is not None:
            self.encoder_offsets_m = np.array(cfg.encoder_offsets_m, dtype=float)
        else:
            r = cfg.encoder_offset_range_m
            self.encoder_offsets_m = self._rng.uniform(-r, r, n)
        q0 = model.inverse_kinematics(self.X)
        robot_cfg = getattr(model, "config", None)
        if getattr(robot_cfg, "home_switch_m", None) is not None:
            #: true carriage positions of the home switches: the machine's robot.home_switch_m
            self.home_switch_m = np.array(robot_cfg.home_switch_m, dtype=float)
        else:
            self.home_switch_m = q0 + cfg.home_switch_offset_m + cfg.home_switch_step_m * np.arange(n)
        self._brake_pos = np.full(n, np.nan)  # engage positions; NaN where released
        self._braked = np.zeros(n, dtype=bool)
        self._brake_scale = np.ones(n)        # saturation of each brake in brake_force_n (a jam: more)
        self._payload_pending = cfg.payload_kg > 0.0
        self.payload_kg = 0.0
        self._h = self.dt / cfg.substeps
        self._fast = hasattr(model, "rail_y") and hasattr(model, "attach") and hasattr(model, "branch")
        #: step with the fused scalar stages (False: the numpy stages, the reference of the tests)
        self._fused = self._fast
        if self._fast:
            self._ry = model.rail_y
            self._rz = model.rail_z
            self._bx, self._by, self._bz = (np.array(model.attach[:, k]) for k in range(3))
            self._L2 = model.length ** 2
            self._br = model.branch
            #: per joint (bx, by, bz, rail_y, rail_z, L^2, branch) as floats, for _stage
            self._joints = [tuple(float(v) for v in t) for t in
                            zip(self._bx, self._by, self._bz, self._ry, self._rz, self._L2, self._br)]
        self._g_vec = model.gravity_vector()
        self._g_list = [float(v) for v in self._g_vec]
        #: stepping with the numba kernels (:mod:`sim_plant.kernels`)
        self.compiled = bool(compiled) and self._fast
        if self.compiled:
            self._init_compiled()
        self._update_joint_state()

    def _init_compiled(self) -> None:
        from sim_plant import kernels

        warm_up()
        self._kernels = kernels
        n, cfg = self.n, self.cfg
        lay = kernels.layout(n)
        ls, lp = lay["S"], lay["P"]
        self._S = S = np.zeros(ls["S_size"].stop)
        self._P = P = np.zeros(lp["P_size"].stop)
        S[ls["X"]] = self.X
        S[ls["bpos"]] = np.nan
        P[lp["joints"]] = np.array(self._joints, dtype=float).ravel()
        P[lp["g"]] = self._g_vec
        P[lp["offsets"]] = self.encoder_offsets_m
        self._P_ma, self._P_mp = P[lp["ma"]], P[lp["mp"]]
        self._P_offsets = P[lp["offsets"]]
        h = self._h
        tau = cfg.lag_time_constant_s
        k = kernels
        sc = P[lp["scalars"]]
        sc[k._CV] = cfg.viscous_n_s_per_m if cfg.viscous_enabled else 0.0
        sc[k._FC] = cfg.coulomb_force_n if cfg.coulomb_enabled else 0.0
        sc[k._IVC] = 1.0 / cfg.coulomb_smoothing_m_s if cfg.coulomb_enabled else 0.0
        sc[k._AR] = cfg.ripple_amplitude_n if cfg.ripple_enabled else 0.0
        sc[k._KR] = 2.0 * math.pi / cfg.ripple_period_m if cfg.ripple_enabled else 0.0
        sc[k._KB], sc[k._DB] = cfg.brake_stiffness_n_per_m, cfg.brake_damping_n_s_per_m
        sc[k._FBMAX] = cfg.brake_force_n
        sc[k._LAG] = 1.0 if cfg.lag_enabled else 0.0
        if cfg.lag_enabled:
            sc[k._E1], sc[k._E2] = math.exp(-0.5 * h / tau), math.exp(-h / tau)
        sc[k._H], sc[k._SUB] = h, cfg.substeps
        sc[k._QUANT], sc[k._QN] = (1.0 if cfg.quantisation_enabled else 0.0), cfg.force_quantum_n
        sc[k._RES] = cfg.encoder_resolution_m
        sc[k._EQUANT] = 1.0 if cfg.encoder_quantisation_enabled else 0.0
        self._set_masses()
        self.X, self.Xdot = S[ls["X"]], S[ls["V"]]
        self.force_act_n, self.force_cmd_n = S[ls["F"]], S[ls["cmd"]]
        self.q, self.qdot = S[ls["q"]], S[ls["qd"]]
        self._brake_pos = S[ls["bpos"]]
        self._braked_f = S[ls["braked"]]
        self._meas = S[ls["meas"]]
        self._views = (self.X, self.Xdot, self.force_act_n, self.q, self.qdot)
        self._no_brakes = np.zeros(n, dtype=bool)
        self.encoder_offsets_m = self._P_offsets

    def _sync_views(self) -> None:
        """Copy attributes rebound from outside back into the state array (compiled mode)."""
        names = ("X", "Xdot", "force_act_n", "q", "qdot")
        for name, view in zip(names, self._views):
            cur = getattr(self, name)
            if cur is not view:
                view[:] = cur
                setattr(self, name, view)

    # ------------------------------------------------------------------ masses
    def _set_masses(self) -> None:
        self._ma, self._mp = self.model.mass_matrices(self.theta)
        self._ma_list = [float(v) for v in self._ma]
        self._mp_list = [float(v) for v in self._mp]
        if getattr(self, "compiled", False):
            self._P_ma[:] = self._ma
            self._P_mp[:] = self._mp

    def jam(self, i: int, force_n: float) -> None:
        """Joint i stuck where it is now: a stop that holds it up to ``force_n`` (the brake's
        spring-damper with that saturation).  It lasts while the caller passes ``brakes[i]`` True
        to :meth:`step` (the motor force of a jammed carriage is taken by the stop)."""
        scale = float(force_n) / self.cfg.brake_force_n
        if self.compiled:
            from sim_plant import kernels

            ls = kernels.layout(self.n)["S"]
            self._S[ls["bpos"].start + i] = self.q[i]
            self._S[ls["braked"].start + i] = scale
            return
        self._brake_pos[i] = self.q[i]
        self._braked[i] = True
        self._brake_scale[i] = scale

    def add_payload(self, mass_kg: float) -> None:
        """Add a point mass to the platform (at its reference point) from now on."""
        self.theta[2] += float(mass_kg)
        self.payload_kg += float(mass_kg)
        self._set_masses()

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
        if self._fast:
            q, qdot, Jm, jdx = self._kin(X, Xdot)
        else:
            Jm = self.model.inverse_jacobian(X)
            q = self.model.inverse_kinematics(X)
            qdot = Jm @ Xdot
            jdx = self.model.inverse_jacobian_dot(X, Xdot) @ Xdot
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
        if self.compiled:
            self._kernels.joint_state(self._S, self._P, self.n)
        elif self._fused:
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
        elif self._fast:
            self.q, self.qdot, _, _ = self._kin(self.X, self.Xdot)
        else:
            self.q = self.model.inverse_kinematics(self.X)
            self.qdot = self.model.joint_velocity(self.X, self.Xdot)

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
        if self.compiled:
            self._step_compiled(force_n, brakes)
            return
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

    def compiled_step_ready(self) -> bool:
        """True when a kernel may step the compiled state (``_S``, ``_P``) as :meth:`step` would
        (``sim_plant.drive_kernels.forces_step``, then :meth:`advanced`); attributes rebound from
        outside are copied back first.  False while a configured payload is still to come
        (:meth:`step` adds it)."""
        if not self.compiled or self._payload_pending:
            return False
        self._state_in_views()
        return True

    def _state_in_views(self) -> None:
        """The compiled state is the views' (attributes rebound from outside copied back)."""
        if self.X is not self._views[0] or self.q is not self._views[3] or self.Xdot is not self._views[1] \
                or self.qdot is not self._views[4] or self.force_act_n is not self._views[2]:
            self._sync_views()

    def advanced(self, steps: int) -> None:
        """Plant time after ``steps`` steps a kernel did on the compiled state (as :meth:`step`
        adds it, one period at a time)."""
        for _ in range(steps):
            self.t += self.dt

    def _step_compiled(self, force_n, brakes) -> None:
        self._state_in_views()
        if type(force_n) is not np.ndarray or force_n.dtype != np.float64 or force_n.ndim != 1:
            force_n = np.ascontiguousarray(force_n, dtype=float)
        if brakes is None:
            brakes = self._no_brakes
        elif type(brakes) is not np.ndarray or brakes.dtype != np.bool_:
            brakes = np.ascontiguousarray(brakes, dtype=bool)
        ok = self._kernels.step(self._S, self._P, force_n, brakes, self.n)
        self.t += self.dt
        if not ok:
            raise diverged(self)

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
        """Encoder reading (n,) in m: q + offset (+ noise), quantised to the resolution."""
        cfg = self.cfg
        if self.compiled and cfg.encoder_noise_counts <= 0.0:
            self._measure()
            return self._meas.copy()
        m = self.q + self.encoder_offsets_m
        res = cfg.encoder_resolution_m
        if cfg.encoder_noise_counts > 0.0:
            m = m + self._rng.normal(0.0, cfg.encoder_noise_counts * res, self.n)
        if cfg.encoder_quantisation_enabled:
            m = np.round(m / res) * res
        return m

    def _measure(self) -> bool:
        """Compiled encoder reading (no noise) into ``_meas``; True when finite."""
        self._sample_inputs_current()
        return self._kernels.measure(self.q, self._S, self._P, self.n)

    def _sample_inputs_current(self) -> None:
        """What the compiled encoder reading reads is current: a rebound ``q`` copied back into the
        state, rebound ``encoder_offsets_m`` into the parameters."""
        if self.q is not self._views[3]:
            self._sync_views()
        if self.encoder_offsets_m is not self._P_offsets:
            self._P_offsets[:] = self.encoder_offsets_m
            self.encoder_offsets_m = self._P_offsets

    def compiled_sample_ready(self) -> bool:
        """True when a SYNC's sample may be taken from the compiled state by a kernel
        (``sim_plant.drive_kernels.drain_port``: ``q``, ``_S``, ``_P``, ``_meas``,
        ``home_switch_m``), as :meth:`sample_arrays` would take it; attributes rebound from
        outside are copied back first, as :meth:`_measure` does."""
        if not self.compiled or self.cfg.encoder_noise_counts > 0.0:
            return False
        self._sample_inputs_current()
        return True

    def sample(self) -> tuple[list[float], list[bool], bool]:
        """What a SYNC samples: (encoder readings, home switches, all readings finite), as lists."""
        if self.compiled and self.cfg.encoder_noise_counts <= 0.0:
            ok = self._measure()
            return self._meas.tolist(), (self.q > self.home_switch_m).tolist(), ok
        m = self.measured_positions()
        return m.tolist(), self.home_switches().tolist(), bool(np.isfinite(m).all())

    def sample_arrays(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """:meth:`sample` as arrays (float, bool; the compiled path's own, overwritten by the next
        call), for the compiled drive bank."""
        if self.compiled and self.cfg.encoder_noise_counts <= 0.0:
            ok = self._measure()
            sw = self.__dict__.get("_switch_buf")
            if sw is None:
                sw = self._switch_buf = np.zeros(self.n, dtype=bool)
            np.greater(self.q, self.home_switch_m, out=sw)
            return self._meas, sw, ok
        m = self.measured_positions()
        return m, self.home_switches(), bool(np.isfinite(m).all())

    def home_switches(self) -> np.ndarray:
        """bool (n,): True where carriage i's true q is above its home switch position."""
        return self.q > self.home_switch_m
