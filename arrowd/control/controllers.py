"""PD, L1 adaptive (eqs. 8-17) and extended L1 (eqs. 20-22) controllers, discrete time, pure.

Units: arguments and outputs are SI (m, m/s, N).  Inside, a controller works in *output units* of
``output_unit_n`` newtons (docs/PAPER.md "Units of the gains": Table 2's gains read with 1 unit = 10 N):
A_m r, Gamma_AD, theta_hat, sigma_hat and the bounds theta_b, sigma_b are in output units, and so is
Theta_hat internally (Y_d Theta_hat_u is a force in output units, Theta_hat_si = unit * Theta_hat_u);
``estimates()`` reports Theta_hat in kg and kg m^2.  The conversion to newtons happens once, at the
end of ``step``, followed by the projection of eq. 24 (when ``cfg.projection``) and the saturation to
``force_limit_n``.

Signs (docs/PAPER.md): the combined error is built as in eq. 8, r = (qdot - qdot_d) + lambda (q - q_d), so
with a Hurwitz A_m the feedback A_m r pushes back; eq. 25's e_q = q_d - q is for reporting only.
With r of eq. 8 the paper's adaptation laws are consistent as printed: the predictor subtracts the
estimate, so theta_hat_dot = +Sigma Proj(theta_hat, P rtilde ||r_t||), and
Theta_hat_dot = -Xi Y_d^T r is the Slotine-Li law for that r.

Discretisation at dt: the predictor is updated exactly (zero-order hold: its error pole A_m - K is at
-6000 rad/s, where Euler would ring with a factor -0.2), C(s) is an exact ZOH biquad per axis, and the
adaptation laws are explicit Euler steps (projection, then clip to the bounds).

``step`` returns a preallocated :class:`ControlOutput` that the next ``step`` overwrites.

``compiled`` (constructor, default ``cfg.compiled``): True runs the step as a numba kernel
(kernels.py) on the object's state arrays, False the numpy code below, which is the reference the
kernels are tested against; both keep their state in the same arrays (estimates, r_hat, C(z)).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from arrowd.control.filters import Biquad, lowpass2_coefficients
from arrowd.control.projection import smooth_projection
from arrowd.model.base import FRICTION_NAMES, THETA_NAMES, friction_columns
from arrowd.states import CONTROLLER_NAMES


class ControlOutput:
    """One step's command and its parts, in N.  Reused: valid until the next ``step``.

    - ``force_n`` (n,): the command sent to the drives: (feedback + adaptive + feedforward), projected
      by R of eq. 24 when enabled, then saturated to +-force_limit_n;
    - ``feedback_n``, ``adaptive_n``, ``feedforward_n`` (n,): the parts before projection;
    - ``saturated`` bool (n,): True where the saturation clipped the command;
    - ``r`` (n,): the combined error of eq. 8 (m/s), for telemetry.

    The float parts are rows of one (5, n) array ``buf`` (force, feedback, adaptive, feedforward, r),
    which the compiled step writes.
    """

    __slots__ = ("buf", "force_n", "feedback_n", "adaptive_n", "feedforward_n", "saturated", "r")

    def __init__(self, n: int):
        self.buf = np.zeros((5, n))
        self.force_n, self.feedback_n, self.adaptive_n, self.feedforward_n, self.r = self.buf
        self.saturated = np.zeros(n, dtype=bool)


class _Base:
    name = "base"

    def __init__(self, cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
        self.cfg = cfg
        self.dt = float(dt)
        self.n = n_joints
        self.unit_n = float(cfg.output_unit_n)
        self.force_limit_n = float(cfg.force_limit_n)
        self.projection = bool(cfg.projection)
        self.compiled = bool(cfg.compiled if compiled is None else compiled)
        self.out = ControlOutput(n_joints)
        self._gamma = np.zeros(n_joints)
        self._eye = np.eye(n_joints)             # stands for R when there is no projection

    @staticmethod
    def _kernels():
        """The kernels module, compiled or loaded from the cache now rather than in a cycle."""
        from arrowd.control import jit, kernels

        jit.warm_up()
        return kernels

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        """Start a run: estimates to their initial values, r_hat(0) = r_0 at the first step."""

    def estimates(self) -> dict:
        return {}

    def freeze(self, frozen: bool) -> None:
        """Hold the parameter estimates Theta_hat where they are (True: the daemon is in a fault)
        or let them adapt again; a controller without them ignores it."""

    def estimates_into(self, theta_hat: np.ndarray, sigma_hat: np.ndarray, Theta_hat: np.ndarray) -> None:
        """Write the estimates into preallocated arrays (zeros where this controller has none):
        the cycle's telemetry and status use this, so no dict or array is made per cycle.
        ``Theta_hat`` may be longer than this controller's (the rest is zeroed)."""
        theta_hat.fill(0.0)
        sigma_hat.fill(0.0)
        Theta_hat.fill(0.0)

    def _finish(self, gamma_units: np.ndarray, R: np.ndarray | None) -> ControlOutput:
        """Units -> N, projection (eq. 24), saturation."""
        out = self.out
        g = self._gamma
        np.multiply(gamma_units, self.unit_n, out=g)
        f = out.force_n
        if self.projection and R is not None:
            np.matmul(R, g, out=f)
        else:
            f[:] = g
        lim = self.force_limit_n
        np.greater(np.abs(f), lim, out=out.saturated)
        np.clip(f, -lim, lim, out=f)
        return out


class PDController(_Base):
    """Gamma = -Kp (q - q_d) - Kd (qdot - qdot_d) (gains in output units), then projection and
    saturation as for the adaptive controllers.  Table 2's A_m r is this PD with Kp = 235 * 725."""

    name = "pd"

    def __init__(self, cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
        super().__init__(cfg, dt, n_joints, compiled)
        self.kp = float(cfg.pd.kp)
        self.kd = float(cfg.pd.kd)
        self._u = np.zeros(n_joints)
        self._r_gain = self.kp / max(self.kd, 1e-300)
        if self.compiled:
            self._kernel = self._kernels().pd_step

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        out = self.out
        if self.compiled:
            use_r = self.projection and R is not None
            self._kernel(q, qdot, q_d, qdot_d, R if use_r else self._eye, use_r, self.kp, self.kd,
                         self._r_gain, self.unit_n, self.force_limit_n, out.buf, out.saturated,
                         self._gamma)
            return out
        u = self._u
        np.subtract(q, q_d, out=u)
        u *= -self.kp
        u -= self.kd * (qdot - qdot_d)
        np.multiply(u, self.unit_n, out=out.feedback_n)
        out.r[:] = (qdot - qdot_d) + (self.kp / max(self.kd, 1e-300)) * (q - q_d)
        return self._finish(u, R)


class L1Controller(_Base):
    """L1 adaptive control, eqs. 8-17 of the paper (see the module docstring for units and signs).

    ||r_t||_Linf (``cfg.l1.rt_norm``): ``current`` = max_i |r_i(t)|; ``running_max`` = the paper's
    truncated norm, the largest ``current`` since reset; ``window`` = the largest over the last
    ``rt_window_s``.
    """

    name = "l1"

    def __init__(self, cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
        super().__init__(cfg, dt, n_joints, compiled)
        from scipy.linalg import solve_continuous_lyapunov

        g = cfg.l1
        n = n_joints
        self.lam = float(g.lam)
        self.a_m = float(g.a_m)
        self.k = float(g.k)
        A_m = self.a_m * np.eye(n)
        #: P solves A_m^T P + P A_m = -Q (eqs. 15-16)
        self.P = solve_continuous_lyapunov(A_m.T, -float(g.q) * np.eye(n))
        if not np.allclose(self.P, np.diag(np.diag(self.P))):
            raise ValueError("this implementation needs a diagonal P (A_m and Q multiples of I)")
        self._p = np.diag(self.P).copy()
        self.adaptation_gain = float(g.adaptation_gain)
        self.eps = float(g.projection_epsilon)
        self._bounds = np.array([[g.theta_b], [g.sigma_b]])      # (2, 1): theta, sigma
        # exact ZOH of rhat_dot = (A_m - K) rhat + (Gamma_AD - eta_hat + K r)
        a = self.a_m - self.k
        self._pred_a = math.exp(a * self.dt)
        self._pred_b = (self._pred_a - 1.0) / a
        b, a_ = lowpass2_coefficients(g.filter_omega_n, g.filter_zeta, self.dt, g.filter_method)
        self.c_filter = Biquad(b, a_, n)
        self.rt_norm = g.rt_norm
        self._window = max(1, int(round(g.rt_window_s / self.dt)))
        self._est = np.zeros((2, n))                             # rows: theta_hat, sigma_hat
        self._y = np.zeros((2, n))
        self.r_hat = np.zeros(n)
        self._r = np.zeros(n)
        self._rn_max = 0.0
        self._rn_hist: deque = deque()
        self._started = False
        if self.compiled:
            self._init_compiled(n)

    def _init_compiled(self, n: int) -> None:
        """Parameters and the state only the kernel uses (layouts: kernels.py)."""
        kern = self._kernels()
        self._kernel = kern.l1_step
        f = self.c_filter
        self._par = np.array([self.lam, self.a_m, self.k, self.eps, self._bounds[0, 0], self._bounds[1, 0],
                              self._pred_a, self._pred_b, f.b0, f.b1, f.b2, f.a1, f.a2, self.dt,
                              self.unit_n, self.force_limit_n, 1.0])
        assert self._par.size == kern.N_L1_PAR
        self._ipar = np.array([kern.RT_MODES[self.rt_norm], self._window, kern.FF_NONE, 0], dtype=np.int64)
        self._gp = self.adaptation_gain * self._p
        self._ist = np.zeros(4, dtype=np.int64)           # started, k, ring head, ring size
        self._fst = np.zeros(1)                           # running max of ||r||
        cap = self._window + 1 if self.rt_norm == "window" else 1
        self._ring_k = np.zeros(cap, dtype=np.int64)
        self._ring_v = np.zeros(cap)
        self._Y0 = np.zeros((n, 4))                       # stand-ins where L1 has no feedforward
        self._theta_arg = np.zeros(4)
        self._tpar = np.zeros((5, 4))

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._est[:] = 0.0
        self.c_filter.reset(0.0)
        self.r_hat[:] = 0.0
        self._rn_max = 0.0
        self._rn_hist.clear()
        self._started = False   # r_hat(0) = r_0 is set from the first step's r
        if self.compiled:
            self._ist.fill(0)
            self._fst.fill(0.0)

    def estimates(self) -> dict:
        return {"theta_hat": self._est[0].copy(), "sigma_hat": self._est[1].copy()}

    def estimates_into(self, theta_hat: np.ndarray, sigma_hat: np.ndarray, Theta_hat: np.ndarray) -> None:
        np.copyto(theta_hat, self._est[0])
        np.copyto(sigma_hat, self._est[1])
        Theta_hat.fill(0.0)

    def _rt(self, rn: float) -> float:
        mode = self.rt_norm
        if mode == "current":
            return rn
        if mode == "running_max":
            if rn > self._rn_max:
                self._rn_max = rn
            return self._rn_max
        h = self._rn_hist          # monotone deque of (k, value): sliding-window maximum, O(1)
        k = self._k
        while h and h[-1][1] <= rn:
            h.pop()
        h.append((k, rn))
        if h[0][0] <= k - self._window:
            h.popleft()
        return h[0][1]

    # ------------------------------------------------------------------ step
    def _l1(self, q, qdot, q_d, qdot_d) -> np.ndarray:
        """Advance the L1 part; returns A_m r + Gamma_AD in output units (a reused buffer)."""
        r = self._r
        np.subtract(q, q_d, out=r)
        r *= self.lam
        r += qdot
        r -= qdot_d
        self.out.r[:] = r
        if not self._started:
            self.r_hat[:] = r
            self._started = True
            self._k = 0
        else:
            self._k += 1
        rn = self._rt(float(np.max(np.abs(r))))
        rtilde = self.r_hat - r
        est = self._est
        y = self._y
        # eqs. 15-16: y = Sigma P rtilde (||r_t||, 1)
        np.multiply(rtilde, self.adaptation_gain * self._p, out=y[1])
        np.multiply(y[1], rn, out=y[0])
        est += self.dt * smooth_projection(est, y, self._bounds, self.eps)
        np.clip(est, -self._bounds, self._bounds, out=est)
        eta = est[0] * rn + est[1]
        gad = self.c_filter.y            # ZOH C(z): output from past inputs, then update with eta
        self.out.adaptive_n[:] = gad
        self.out.adaptive_n *= self.unit_n
        gm = self.a_m * r
        self.out.feedback_n[:] = gm
        self.out.feedback_n *= self.unit_n
        # eq. 14, exact ZOH with the inputs held over the step
        self.r_hat *= self._pred_a
        self.r_hat += self._pred_b * (gad - eta + self.k * r)
        gm += gad
        self.c_filter.step(eta)          # advances c_filter.y to the next step's Gamma_AD
        return gm

    def _step_compiled(self, q, qdot, q_d, qdot_d, Y_d, R) -> ControlOutput:
        out = self.out
        use_r = self.projection and R is not None
        self._kernel(q, qdot, q_d, qdot_d, self._Y0 if Y_d is None else Y_d, R if use_r else self._eye,
                     use_r, self._par, self._ipar, self._gp, self._ist, self._fst, self._ring_k,
                     self._ring_v, self._est, self.r_hat, self.c_filter.state, self._theta_arg,
                     self._tpar, out.buf, out.saturated, self._gamma)
        return out

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        if self.compiled:
            return self._step_compiled(q, qdot, q_d, qdot_d, None, R)
        g = self._l1(q, qdot, q_d, qdot_d)
        return self._finish(g, R)


class ExtendedL1Controller(L1Controller):
    """Extended L1 (eqs. 20-22): L1 plus the adaptive feedforward Y_d Theta_hat,
    Theta_hat_dot = -Xi Y_d^T r, Theta_hat(0) = 0 (Xi and Theta_hat in output units).

    Beyond the paper, the estimates are bounded and can be frozen: each component of Theta_hat is
    kept in its interval of ``cfg.theta_bounds_si`` (masses and inertia in [0, k x the model's
    value]) by the projection L1's estimates have (the smooth projection about the interval's
    middle, then a clip), and Theta_hat does not move in a step whose command saturated a drive
    or while :meth:`freeze` holds it (the daemon in a fault).  Inside its interval and unsaturated,
    the update is eq. 22's.
    """

    name = "extended_l1"
    #: Theta_hat = (m_as, m_ap, m_p, I_p): eq. 19's columns
    n_params = 4
    theta_names = THETA_NAMES

    def __init__(self, cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
        super().__init__(cfg, dt, n_joints, compiled)
        self.xi = np.array(self._gains(cfg), dtype=float)
        m = self.n_params
        if self.xi.shape != (m,):
            raise ValueError(f"{self.name} needs {m} adaptation gains, got {self.xi.shape}")
        self._xi_dt = self.xi * self.dt
        low, high = cfg.theta_bounds_si(m)
        #: Theta_hat's interval in output units
        self.theta_low_u, self.theta_high_u = low / self.unit_n, high / self.unit_n
        self._mid = 0.5 * (self.theta_low_u + self.theta_high_u)
        self._half = 0.5 * (self.theta_high_u - self.theta_low_u)
        self.Theta_hat_u = np.zeros(m)
        self.frozen = False
        self._Y = np.zeros((n_joints, m))
        self._x = np.zeros(m)
        if self.compiled:
            kern = self._kernels()
            self._ipar[2] = kern.FF_PAPER
            self._theta_arg = self.Theta_hat_u
            self._tpar = np.stack([self._xi_dt, self.theta_low_u, self.theta_high_u, self._mid, self._half])

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.xi

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        super().reset(q, qdot)
        self.Theta_hat_u[:] = 0.0

    def freeze(self, frozen: bool) -> None:
        self.frozen = bool(frozen)
        if self.compiled:
            self._ipar[3] = int(self.frozen)

    def estimates(self) -> dict:
        """L1's estimates (output units) and Theta_hat in SI (kg, kg m^2, then N s/m and N for the
        friction pair) with the names of its components."""
        d = super().estimates()
        d["Theta_hat"] = self.Theta_hat_u * self.unit_n
        d["Theta_names"] = list(self.theta_names)
        return d

    def estimates_into(self, theta_hat: np.ndarray, sigma_hat: np.ndarray, Theta_hat: np.ndarray) -> None:
        super().estimates_into(theta_hat, sigma_hat, Theta_hat)
        np.multiply(self.Theta_hat_u, self.unit_n, out=Theta_hat[:self.n_params])

    def _regressor(self, Y_d: np.ndarray, qdot_d: np.ndarray) -> np.ndarray:
        """The regressor Theta_hat multiplies: Y_d of eq. 19 itself."""
        return Y_d

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        if self.compiled:
            return self._step_compiled(q, qdot, q_d, qdot_d, Y_d, R)
        g = self._l1(q, qdot, q_d, qdot_d)
        Y = self._regressor(Y_d, qdot_d)
        ff = Y @ self.Theta_hat_u
        np.multiply(ff, self.unit_n, out=self.out.feedforward_n)
        g += ff
        out = self._finish(g, R)
        if not self.frozen and not out.saturated.any():
            self._adapt(Y)
        return out

    def _adapt(self, Y: np.ndarray) -> None:
        """Eq. 22 by explicit Euler (Theta_hat of this step was used above), projected: the step
        y = -Xi dt Y^T r through the smooth projection about the interval's middle, then a clip
        to the interval."""
        x = self._x
        step = self._r @ Y
        np.multiply(step, -self._xi_dt, out=step)
        np.subtract(self.Theta_hat_u, self._mid, out=x)
        self.Theta_hat_u += smooth_projection(x, step, self._half, self.eps)
        np.clip(self.Theta_hat_u, self.theta_low_u, self.theta_high_u, out=self.Theta_hat_u)


class ExtendedL1FrictionController(ExtendedL1Controller):
    """Extended L1 with friction in the adaptive feedforward (beyond the paper): the regressor is
    eq. 19's with two columns after it, the model's friction columns at the desired joint velocity
    (:func:`arrowd.model.friction_columns`: qdot_d for a viscous coefficient shared by the rails,
    tanh(qdot_d / ``cfg.friction.smoothing_m_s``) for a Coulomb force), so Theta_hat = (m_as, m_ap,
    m_p, I_p, b, F_c) with its own gains ``cfg.friction.xi`` and bounds (friction in [0, max])."""

    name = "extended_l1_friction"
    n_params = 6
    theta_names = THETA_NAMES + FRICTION_NAMES

    def __init__(self, cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
        super().__init__(cfg, dt, n_joints, compiled)
        self.smoothing_m_s = float(cfg.friction.smoothing_m_s)
        if self.compiled:
            kern = self._kernels()
            self._ipar[2] = kern.FF_FRICTION
            self._par[kern._VS] = self.smoothing_m_s

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.friction.xi

    def _regressor(self, Y_d: np.ndarray, qdot_d: np.ndarray) -> np.ndarray:
        Y = self._Y
        Y[:, :4] = Y_d
        friction_columns(qdot_d, self.smoothing_m_s, out=Y[:, 4:])
        return Y


#: controller name (config ``control.controller``) -> class, in ``arrowd.states.CONTROLLER_NAMES``'s order
CONTROLLERS = {cls.name: cls for cls in (PDController, L1Controller, ExtendedL1Controller,
                                         ExtendedL1FrictionController)}
assert tuple(CONTROLLERS) == CONTROLLER_NAMES


def make_controller(name: str, control_cfg, dt: float, n_joints: int = 6, compiled: bool | None = None):
    """Build the controller ``name`` ("pd", "l1", "extended_l1", "extended_l1_friction") from a ControlConfig;
    ``compiled`` None takes ``control_cfg.compiled``.

    :raises ValueError: unknown name
    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r} (expected one of {', '.join(CONTROLLERS)})") from None
    return cls(control_cfg, dt, n_joints, compiled)
