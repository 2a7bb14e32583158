"""The true robot: forward dynamics (paper eq. 4, corrected in docs/GEOMETRY.md) plus unmodelled effects.

The plant integrates the platform state (X, Xdot) with fixed-step RK4 (``cfg.substeps`` RK4 steps per
plant step).  The joint force acting on carriage i during a step is

    f_i = F_i(t) - c_v qdot_i - F_c tanh(qdot_i / v_c) + A_r sin(2 pi q_i / p_r) + brake_i

where F(t) is the current loop's output: a first-order lag (time constant tau) behind the command,
quantised to the drive unit (rated force / 1000) and held over the step.  With the command u held,
F(t0 + s) = u + (F(t0) - u) exp(-s / tau) is evaluated exactly at each RK4 stage time, so the lag
costs no accuracy.  Every effect has a switch in :class:`sim_plant.config.PlantConfig`.

The platform's true masses are the robot model's ``theta_true`` (docs/GEOMETRY.md) plus any payload
(added to m_p, a point mass at the reference point).  The step is the numba kernels of
:mod:`sim_plant.kernels` for the rail-and-arm layout (one call per step: the kinematics, forces and
mass matrix fused into one scalar loop over the joints, the SPD 4x4 system solved by Cholesky);
``tests/oracles/plant_dynamics.py`` holds the numpy form of the same equations (and the model's
general ``forward_dynamics``) that the tests hold the kernels to.  ``X``, ``Xdot``, ``q``,
``qdot``, ``force_act_n`` and ``force_cmd_n`` are views of one state array, updated in place by
each step (an attribute rebound from outside is copied back in before the next step).

Encoder: ``measured_positions()`` returns q (+ Gaussian noise in counts) + offset, quantised to the
resolution.  Velocity is not measured: controllers difference the quantised position.

Deterministic for a given seed: the only randomness (offsets, noise) comes from one
``numpy.random.Generator`` seeded at construction.
"""

from __future__ import annotations

import math

import numpy as np

from sim_plant import kernels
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
    kernels.warm_up()


class RobotPlant:
    """The true robot: integrates eq. 4 with true masses plus unmodelled effects (fixed step,
    deterministic per seed), with the numba kernels of :mod:`sim_plant.kernels` (compiled, or
    loaded from cache, here).

    :param model: a :class:`arrowd.model.RobotModel` of the rail-and-arm layout (geometry and true
        masses)
    :param cfg: the plant's effects (:class:`PlantConfig`; ``PlantConfig()`` for docs/PAPER.md's defaults)
    :param dt: plant step in s (one controller period)
    :param seed: overrides ``cfg.seed`` when given
    :param X0: initial pose (4,); default ``cfg.initial_pose`` or the model's home pose.  The robot
        starts at rest with zero motor force.
    """

    def __init__(self, model, cfg: PlantConfig | None = None, dt: float = 2e-4, seed: int | None = None,
                 X0=None):
        if not (hasattr(model, "rail_y") and hasattr(model, "attach") and hasattr(model, "branch")):
            raise TypeError(f"the plant's kernels step the rail-and-arm layout; {type(model).__name__} "
                            "is not one")
        self.model = model
        self.cfg = cfg = PlantConfig() if cfg is None else cfg
        self.dt = float(dt)
        self.t = 0.0
        self.n = n = model.n_joints
        self._rng = np.random.default_rng(cfg.seed if seed is None else seed)
        if X0 is None:
            X0 = cfg.initial_pose if cfg.initial_pose is not None else model.home_pose
        X0 = np.array(X0, dtype=float)
        self.theta = np.array(model.theta_true, dtype=float)
        if cfg.encoder_offsets_m is not None:
            offsets = np.array(cfg.encoder_offsets_m, dtype=float)
        else:
            r = cfg.encoder_offset_range_m
            offsets = self._rng.uniform(-r, r, n)
        q0 = model.inverse_kinematics(X0)
        robot_cfg = getattr(model, "config", None)
        if getattr(robot_cfg, "home_switch_m", None) is not None:
            #: true carriage positions of the home switches: the machine's robot.home_switch_m
            self.home_switch_m = np.array(robot_cfg.home_switch_m, dtype=float)
        else:
            self.home_switch_m = q0 + cfg.home_switch_offset_m + cfg.home_switch_step_m * np.arange(n)
        self._payload_pending = cfg.payload_kg > 0.0
        self.payload_kg = 0.0
        #: per joint (bx, by, bz, rail_y, rail_z, L^2, branch): the kernels' geometry
        self._joints = [tuple(float(v) for v in t) for t in
                        zip(model.attach[:, 0], model.attach[:, 1], model.attach[:, 2], model.rail_y,
                            model.rail_z, model.length ** 2, model.branch)]
        self._g_vec = model.gravity_vector()
        self._h = self.dt / cfg.substeps
        self._init_state(X0, offsets)
        self._update_joint_state()

    def _init_state(self, X0: np.ndarray, offsets: np.ndarray) -> None:
        """The kernels' state ``_S`` and parameters ``_P``, and the views of them."""
        warm_up()
        n, cfg = self.n, self.cfg
        lay = kernels.layout(n)
        ls, lp = lay["S"], lay["P"]
        self._S = S = np.zeros(ls["S_size"].stop)
        self._P = P = np.zeros(lp["P_size"].stop)
        S[ls["X"]] = X0
        S[ls["bpos"]] = np.nan
        P[lp["joints"]] = np.array(self._joints, dtype=float).ravel()
        P[lp["g"]] = self._g_vec
        P[lp["offsets"]] = offsets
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
        self.force_act_n = S[ls["F"]]        #: current-loop output (force acting), N
        self.force_cmd_n = S[ls["cmd"]]      #: last command after quantisation, N
        self.q, self.qdot = S[ls["q"]], S[ls["qd"]]
        self._brake_pos = S[ls["bpos"]]      # engage positions; NaN where released
        self._braked_f = S[ls["braked"]]     # per joint 0, or the brake's saturation scale
        self._meas = S[ls["meas"]]
        self._views = (self.X, self.Xdot, self.force_act_n, self.q, self.qdot)
        self._no_brakes = np.zeros(n, dtype=bool)
        self.encoder_offsets_m = self._P_offsets

    def _sync_views(self) -> None:
        """Copy attributes rebound from outside back into the state array."""
        names = ("X", "Xdot", "force_act_n", "q", "qdot")
        for name, view in zip(names, self._views):
            cur = getattr(self, name)
            if cur is not view:
                view[:] = cur
                setattr(self, name, view)

    # ------------------------------------------------------------------ masses
    def _set_masses(self) -> None:
        self._ma, self._mp = self.model.mass_matrices(self.theta)
        self._P_ma[:] = self._ma
        self._P_mp[:] = self._mp

    def jam(self, i: int, force_n: float) -> None:
        """Joint i stuck where it is now: a stop that holds it up to ``force_n`` (the brake's
        spring-damper with that saturation).  It lasts while the caller passes ``brakes[i]`` True
        to :meth:`step` (the motor force of a jammed carriage is taken by the stop)."""
        self._state_in_views()
        self._brake_pos[i] = self.q[i]
        self._braked_f[i] = float(force_n) / self.cfg.brake_force_n

    def add_payload(self, mass_kg: float) -> None:
        """Add a point mass to the platform (at its reference point) from now on."""
        self.theta[2] += float(mass_kg)
        self.payload_kg += float(mass_kg)
        self._set_masses()

    # ------------------------------------------------------------------ stepping
    def _update_joint_state(self) -> None:
        kernels.joint_state(self._S, self._P, self.n)

    def step(self, force_n: np.ndarray, brakes: np.ndarray | None = None) -> None:
        """Advance by dt with the commanded motor forces (N, held constant over the step).

        :param brakes: bool (n,), True where a drive is not enabled and its brake holds the carriage:
            that drive produces no force, and a spring-damper toward the position where the brake
            engaged (saturating at ``cfg.brake_force_n``) holds it, so a fully braked robot stays put.
        """
        if self._payload_pending and self.t + 0.5 * self.dt >= self.cfg.payload_at_s:
            self._payload_pending = False
            self.add_payload(self.cfg.payload_kg)
        self._state_in_views()
        if type(force_n) is not np.ndarray or force_n.dtype != np.float64 or force_n.ndim != 1:
            force_n = np.ascontiguousarray(force_n, dtype=float)
        if brakes is None:
            brakes = self._no_brakes
        elif type(brakes) is not np.ndarray or brakes.dtype != np.bool_:
            brakes = np.ascontiguousarray(brakes, dtype=bool)
        ok = kernels.step(self._S, self._P, force_n, brakes, self.n)
        self.t += self.dt
        if not ok:
            raise diverged(self)

    def compiled_step_ready(self) -> bool:
        """True when a kernel may step the state (``_S``, ``_P``) as :meth:`step` would
        (``sim_plant.drive_kernels.forces_step``, then :meth:`advanced`); attributes rebound from
        outside are copied back first.  False while a configured payload is still to come
        (:meth:`step` adds it)."""
        if self._payload_pending:
            return False
        self._state_in_views()
        return True

    def _state_in_views(self) -> None:
        """The kernels' state is the views' (attributes rebound from outside copied back)."""
        if self.X is not self._views[0] or self.q is not self._views[3] or self.Xdot is not self._views[1] \
                or self.qdot is not self._views[4] or self.force_act_n is not self._views[2]:
            self._sync_views()

    def advanced(self, steps: int) -> None:
        """Plant time after ``steps`` steps a kernel did on the state (as :meth:`step` adds it,
        one period at a time)."""
        for _ in range(steps):
            self.t += self.dt

    # ------------------------------------------------------------------ sensors
    def measured_positions(self) -> np.ndarray:
        """Encoder reading (n,) in m: q (+ noise) + offset, quantised to the resolution."""
        self._measure()
        return self._meas.copy()

    def _measure(self) -> bool:
        """The encoder reading into ``_meas`` (with ``encoder_noise_counts``, a draw of the noise
        added to q first); True when finite."""
        self._sample_inputs_current()
        cfg = self.cfg
        q = self.q
        if cfg.encoder_noise_counts > 0.0:
            q = q + self._rng.normal(0.0, cfg.encoder_noise_counts * cfg.encoder_resolution_m, self.n)
        return kernels.measure(q, self._S, self._P, self.n)

    def _sample_inputs_current(self) -> None:
        """What the encoder reading reads is current: a rebound ``q`` copied back into the state,
        rebound ``encoder_offsets_m`` into the parameters."""
        if self.q is not self._views[3]:
            self._sync_views()
        if self.encoder_offsets_m is not self._P_offsets:
            self._P_offsets[:] = self.encoder_offsets_m
            self.encoder_offsets_m = self._P_offsets

    def compiled_sample_ready(self) -> bool:
        """True when a SYNC's sample may be taken from the state by a kernel
        (``sim_plant.drive_kernels.drain_port``: ``q``, ``_S``, ``_P``, ``_meas``,
        ``home_switch_m``), as :meth:`sample_arrays` would take it (not with encoder noise: its draw
        is numpy's); attributes rebound from outside are copied back first, as :meth:`_measure` does."""
        if self.cfg.encoder_noise_counts > 0.0:
            return False
        self._sample_inputs_current()
        return True

    def sample(self) -> tuple[list[float], list[bool], bool]:
        """What a SYNC samples: (encoder readings, home switches, all readings finite), as lists."""
        ok = self._measure()
        return self._meas.tolist(), (self.q > self.home_switch_m).tolist(), ok

    def sample_arrays(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """:meth:`sample` as arrays (float, bool; the plant's own, overwritten by the next call),
        for the drive bank."""
        ok = self._measure()
        sw = self.__dict__.get("_switch_buf")
        if sw is None:
            sw = self._switch_buf = np.zeros(self.n, dtype=bool)
        np.greater(self.q, self.home_switch_m, out=sw)
        return self._meas, sw, ok

    def home_switches(self) -> np.ndarray:
        """bool (n,): True where carriage i's true q is above its home switch position."""
        return self.q > self.home_switch_m
