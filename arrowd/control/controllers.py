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

``step`` returns a preallocated :class:`ControlOutput` that the next ``step`` overwrites.  The step
is a numba kernel (kernels.py: ``pd_step``, ``l1_step``) on the object's state arrays, which the
cycle's steady path steps too (:meth:`_Base.kernel_arrays` lends them); ``tests/oracles`` holds
the same equations in numpy, the reference the kernels are tested against.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from arrowd.control.codes import (
    FF_FRICTION,
    FF_NONE,
    FF_PAPER,
    KIND_L1,
    KIND_PD,
    N_L1_PAR,
    PAR_SMOOTHING,
    RT_MODES,
)
from arrowd.control.filters import Biquad, lowpass2_coefficients
from arrowd.control.jit import warmed_kernels
from arrowd.model.base import FRICTION_NAMES, THETA_NAMES
from arrowd.states import CONTROLLER_NAMES


class ControlOutput:
    """One step's command and its parts, in N.  Reused: valid until the next ``step``.

    - ``force_n`` (n,): the command sent to the drives: (feedback + adaptive + feedforward), projected
      by R of eq. 24 when enabled, then saturated to +-force_limit_n;
    - ``feedback_n``, ``adaptive_n``, ``feedforward_n`` (n,): the parts before projection;
    - ``saturated`` bool (n,): True where the saturation clipped the command;
    - ``r`` (n,): the combined error of eq. 8 (m/s), for telemetry.

    The float parts are rows of one (5, n) array ``buf`` (force, feedback, adaptive, feedforward, r),
    which the step's kernel writes.
    """

    __slots__ = ("buf", "force_n", "feedback_n", "adaptive_n", "feedforward_n", "saturated", "r")

    def __init__(self, n: int):
        self.buf = np.zeros((5, n))
        self.force_n, self.feedback_n, self.adaptive_n, self.feedforward_n, self.r = self.buf
        self.saturated = np.zeros(n, dtype=bool)


class ControllerArrays(NamedTuple):
    """What a controller lends the kernels (:meth:`_Base.kernel_arrays`): its step's parameters and
    the arrays of its state and output, which it never reallocates.  ``kind`` is ``KIND_PD``
    (``pd_gains`` = (kp, kd, r gain), the L1 arrays None) or ``KIND_L1`` (``l1_step``'s
    arguments, layouts in kernels.py); ``est`` (2, n) theta_hat and sigma_hat (None for a PD),
    ``theta`` Theta_hat in output units, of which ``n_theta`` are this controller's (0: none)."""

    kind: int
    projection: bool
    unit_n: float
    force_limit_n: float
    out: np.ndarray
    saturated: np.ndarray
    scratch: np.ndarray
    pd_gains: tuple | None = None
    par: np.ndarray | None = None
    ipar: np.ndarray | None = None
    gp: np.ndarray | None = None
    ist: np.ndarray | None = None
    fst: np.ndarray | None = None
    ring_k: np.ndarray | None = None
    ring_v: np.ndarray | None = None
    est: np.ndarray | None = None
    r_hat: np.ndarray | None = None
    filt: np.ndarray | None = None
    theta: np.ndarray | None = None
    tpar: np.ndarray | None = None
    n_theta: int = 0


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
        """Write the estimates into preallocated arrays (zeros where this controller has none).
        ``Theta_hat`` may be longer than this controller's (the rest is zeroed)."""
        theta_hat.fill(0.0)
        sigma_hat.fill(0.0)
        Theta_hat.fill(0.0)

    def kernel_arrays(self) -> ControllerArrays:
        """The parameters and arrays this controller lends the kernels (the cycle's steady path)."""
        raise NotImplementedError


class PDController(_Base):
    """Gamma = -Kp (q - q_d) - Kd (qdot - qdot_d) (gains in output units), then projection and
    saturation as for the adaptive controllers.  Table 2's A_m r is this PD with Kp = 235 * 725."""

    name = "pd"

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        self.kp = float(cfg.pd.kp)
        self.kd = float(cfg.pd.kd)
        self._r_gain = self.kp / max(self.kd, 1e-300)
        self._kernel = warmed_kernels().pd_step

    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        out = self.out
        use_r = self.projection and R is not None
        self._kernel(q, qdot, q_d, qdot_d, R if use_r else self._eye, use_r, self.kp, self.kd,
                     self._r_gain, self.unit_n, self.force_limit_n, out.buf, out.saturated,
                     self._gamma)
        return out

    def kernel_arrays(self) -> ControllerArrays:
        out = self.out
        return ControllerArrays(KIND_PD, self.projection, self.unit_n, self.force_limit_n, out.buf,
                                out.saturated, self._gamma, pd_gains=(self.kp, self.kd, self._r_gain))


class L1Controller(_Base):
    """L1 adaptive control, eqs. 8-17 of the paper (see the module docstring for units and signs).

    ||r_t||_Linf (``cfg.l1.rt_norm``): ``current`` = max_i |r_i(t)|; ``running_max`` = the paper's
    truncated norm, the largest ``current`` since reset; ``window`` = the largest over the last
    ``rt_window_s``.
    """

    name = "l1"
    #: the feedforward mode of the L1 step (kernels.py's ipar[2])
    _feedforward = FF_NONE

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        # scipy: heavy, needed at construction only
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
        self.theta_b, self.sigma_b = float(g.theta_b), float(g.sigma_b)
        # exact ZOH of rhat_dot = (A_m - K) rhat + (Gamma_AD - eta_hat + K r)
        a = self.a_m - self.k
        self._pred_a = math.exp(a * self.dt)
        self._pred_b = (self._pred_a - 1.0) / a
        b, a_ = lowpass2_coefficients(g.filter_omega_n, g.filter_zeta, self.dt, g.filter_method)
        self.c_filter = Biquad(b, a_, n)
        self.rt_norm = g.rt_norm
        self._window = max(1, int(round(g.rt_window_s / self.dt)))
        self._est = np.zeros((2, n))                             # rows: theta_hat, sigma_hat
        self.r_hat = np.zeros(n)
        self._kernel = warmed_kernels().l1_step
        f = self.c_filter
        self._par = np.array([self.lam, self.a_m, self.k, self.eps, self.theta_b, self.sigma_b,
                              self._pred_a, self._pred_b, f.b0, f.b1, f.b2, f.a1, f.a2, self.dt,
                              self.unit_n, self.force_limit_n, 1.0])
        assert self._par.size == N_L1_PAR
        self._ipar = np.array([RT_MODES[self.rt_norm], self._window, self._feedforward, 0], dtype=np.int64)
        self._gp = self.adaptation_gain * self._p
        self._ist = np.zeros(4, dtype=np.int64)           # started, k, ring head, ring size
        self._fst = np.zeros(1)                           # running max of ||r||
        cap = self._window + 1 if self.rt_norm == "window" else 1
        self._ring_k = np.zeros(cap, dtype=np.int64)
        self._ring_v = np.zeros(cap)
        self._Y0 = np.zeros((n, 4))                       # stand-ins where L1 has no feedforward
        self._theta = np.zeros(4)
        self._tpar = np.zeros((5, 4))

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._est[:] = 0.0
        self.c_filter.reset(0.0)
        self.r_hat[:] = 0.0
        self._ist.fill(0)      # r_hat(0) = r_0 is set from the first step's r
        self._fst.fill(0.0)

    def estimates(self) -> dict:
        return {"theta_hat": self._est[0].copy(), "sigma_hat": self._est[1].copy()}

    def estimates_into(self, theta_hat: np.ndarray, sigma_hat: np.ndarray, Theta_hat: np.ndarray) -> None:
        np.copyto(theta_hat, self._est[0])
        np.copyto(sigma_hat, self._est[1])
        Theta_hat.fill(0.0)

    def kernel_arrays(self) -> ControllerArrays:
        out = self.out
        return ControllerArrays(KIND_L1, self.projection, self.unit_n, self.force_limit_n, out.buf,
                                out.saturated, self._gamma, par=self._par, ipar=self._ipar,
                                gp=self._gp, ist=self._ist, fst=self._fst, ring_k=self._ring_k,
                                ring_v=self._ring_v, est=self._est, r_hat=self.r_hat,
                                filt=self.c_filter.state, theta=self._theta, tpar=self._tpar,
                                n_theta=0 if self._feedforward == FF_NONE else self._theta.size)

    # ------------------------------------------------------------------ step
    def step(self, q, qdot, q_d, qdot_d, qddot_d=None, Y_d=None, R=None) -> ControlOutput:
        out = self.out
        use_r = self.projection and R is not None
        if self._feedforward == FF_NONE or Y_d is None:
            Y_d = self._Y0
        self._kernel(q, qdot, q_d, qdot_d, Y_d, R if use_r else self._eye, use_r, self._par,
                     self._ipar, self._gp, self._ist, self._fst, self._ring_k, self._ring_v,
                     self._est, self.r_hat, self.c_filter.state, self._theta, self._tpar, out.buf,
                     out.saturated, self._gamma)
        return out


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
    _feedforward = FF_PAPER

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        self.xi = np.array(self._gains(cfg), dtype=float)
        m = self.n_params
        if self.xi.shape != (m,):
            raise ValueError(f"{self.name} needs {m} adaptation gains, got {self.xi.shape}")
        low, high = cfg.theta_bounds_si(m)
        #: Theta_hat's interval in output units
        self.theta_low_u, self.theta_high_u = low / self.unit_n, high / self.unit_n
        mid = 0.5 * (self.theta_low_u + self.theta_high_u)
        half = 0.5 * (self.theta_high_u - self.theta_low_u)
        #: Theta_hat in output units (the kernel's state: changed in place only)
        self.Theta_hat_u = self._theta = np.zeros(m)
        self.frozen = False
        self._tpar = np.stack([self.xi * self.dt, self.theta_low_u, self.theta_high_u, mid, half])

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.xi

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        super().reset(q, qdot)
        self.Theta_hat_u[:] = 0.0

    def freeze(self, frozen: bool) -> None:
        self.frozen = bool(frozen)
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


class ExtendedL1FrictionController(ExtendedL1Controller):
    """Extended L1 with friction in the adaptive feedforward (beyond the paper): the regressor is
    eq. 19's with two columns after it, the model's friction columns at the desired joint velocity
    (:func:`arrowd.model.friction_columns`: qdot_d for a viscous coefficient shared by the rails,
    tanh(qdot_d / ``cfg.friction.smoothing_m_s``) for a Coulomb force), so Theta_hat = (m_as, m_ap,
    m_p, I_p, b, F_c) with its own gains ``cfg.friction.xi`` and bounds (friction in [0, max])."""

    name = "extended_l1_friction"
    n_params = 6
    theta_names = THETA_NAMES + FRICTION_NAMES
    _feedforward = FF_FRICTION

    def __init__(self, cfg, dt: float, n_joints: int = 6):
        super().__init__(cfg, dt, n_joints)
        self.smoothing_m_s = float(cfg.friction.smoothing_m_s)
        self._par[PAR_SMOOTHING] = self.smoothing_m_s

    @staticmethod
    def _gains(cfg) -> np.ndarray:
        return cfg.friction.xi


#: controller name (config ``control.controller``) -> class, in ``arrowd.states.CONTROLLER_NAMES``'s order
CONTROLLERS = {cls.name: cls for cls in (PDController, L1Controller, ExtendedL1Controller,
                                         ExtendedL1FrictionController)}
assert tuple(CONTROLLERS) == CONTROLLER_NAMES


def make_controller(name: str, control_cfg, dt: float, n_joints: int = 6):
    """Build the controller ``name`` ("pd", "l1", "extended_l1", "extended_l1_friction") from a ControlConfig.

    :raises ValueError: unknown name
    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r} (expected one of {', '.join(CONTROLLERS)})") from None
    return cls(control_cfg, dt, n_joints)
