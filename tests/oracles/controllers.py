"""Oracle: the controllers' steps in numpy (PD, L1 of eqs. 8-17, extended L1 of eqs. 20-22, with
friction columns), the reference ``kernels.pd_step`` and ``kernels.l1_step`` are held to (1e-12:
numpy's matrix products call BLAS where the kernels loop).  The same constructors, ``reset``,
``step``, ``estimates``, ``estimates_into`` and ``freeze`` as ``arrowd.control``'s classes; the
units, signs and discretisation are theirs (``arrowd/control/controllers.py``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from arrowd.control.controllers import ControlOutput
from arrowd.control.filters import lowpass2_coefficients
from arrowd.model.base import FRICTION_NAMES, THETA_NAMES, friction_columns

from oracles.filters import BiquadOracle as Biquad
from oracles.projection import smooth_projection


class _Base:
    name = "base"

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        self.cfg = cfg
        self.dt = float(dt)
        self.n = n_joints
        self.unit_n = float(cfg.output_unit_n)
        self.force_limit_n = float(cfg.force_limit_n)
        self.projection = bool(cfg.projection)
        self.out = ControlOutput(n_joints)
        self._gamma = np.zeros(n_joints)
        self._eye = np.eye(n_joints)             # stands for R when there is no projection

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

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        self.kp = float(cfg.pd.kp)
        self.kd = float(cfg.pd.kd)
        self._u = np.zeros(n_joints)

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        out = self.out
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

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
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

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._est[:] = 0.0
        self.c_filter.reset(0.0)
        self.r_hat[:] = 0.0
        self._rn_max = 0.0
        self._rn_hist.clear()
        self._started = False   # r_hat(0) = r_0 is set from the first step's r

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

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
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

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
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

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.xi

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        super().reset(q, qdot)
        self.Theta_hat_u[:] = 0.0

    def freeze(self, frozen: bool) -> None:
        self.frozen = bool(frozen)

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

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        self.smoothing_m_s = float(cfg.friction.smoothing_m_s)

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.friction.xi

    def _regressor(self, Y_d: np.ndarray, qdot_d: np.ndarray) -> np.ndarray:
        Y = self._Y
        Y[:, :4] = Y_d
        friction_columns(qdot_d, self.smoothing_m_s, out=Y[:, 4:])
        return Y


#: controller name -> oracle class
ORACLES = {cls.name: cls for cls in (PDController, L1Controller, ExtendedL1Controller,
                                     ExtendedL1FrictionController)}


def make_oracle(name: str, control_cfg, dt: float, n_joints: int = 6):
    """The numpy oracle of controller ``name``, built as ``arrowd.control.make_controller`` builds it."""
    return ORACLES[name](control_cfg, dt, n_joints)
