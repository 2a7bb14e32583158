"""The ``control`` section: controller choice and gains (paper Table 2 by default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arrowd.config.reader import Section
from arrowd.states import CONTROLLER_NAMES as CONTROLLERS

RT_NORMS = ("current", "running_max", "window")
#: extended_l1_friction's Xi when the config gives none (bench/tune_xi.py on the reference run)
FRICTION_XI = (50.0, 100.0, 25.0, 60.0, 3000.0, 100.0)


@dataclass(frozen=True)
class PDGains:
    kp: float       #: output units per m
    kd: float       #: output units per m/s


@dataclass(frozen=True)
class L1Gains:
    lam: float                  #: lambda of eq. 8, 1/s
    a_m: float                  #: A_m = a_m I (Hurwitz: a_m < 0)
    theta_b: float
    sigma_b: float
    adaptation_gain: float      #: Sigma of eqs. 15-16
    k: float                    #: K = k I of eq. 14
    q: float                    #: Q = q I of the Lyapunov equation
    filter_omega_n: float       #: C(s) natural frequency, rad/s
    filter_zeta: float
    rt_norm: str                #: how ||r_t||_Linf is computed
    rt_window_s: float
    projection_epsilon: float
    filter_method: str = "zoh"  #: discretisation of C(s): zoh (exact for held inputs) | tustin


@dataclass(frozen=True)
class EstimateBounds:
    """The interval each Theta_hat component of the extended controllers is kept in (SI)."""

    mass_factor: float          #: masses and inertia in [0, mass_factor x the model's value]
    viscous_max_n_s_per_m: float
    coulomb_max_n: float


@dataclass(frozen=True)
class FrictionGains:
    """extended_l1_friction: the paper's regressor plus a viscous and a Coulomb column."""

    xi: np.ndarray              #: (6,) adaptation gains, output units (the paper's four, viscous, Coulomb)
    smoothing_m_s: float        #: the Coulomb column is tanh(qdot_d / smoothing_m_s)


@dataclass(frozen=True)
class ControlConfig:
    output_unit_n: float        #: newtons per controller output unit (docs/PAPER.md)
    controller: str
    force_limit_n: float
    projection: bool
    pd: PDGains
    l1: L1Gains
    xi: np.ndarray              #: (4,) Xi of eq. 22, in output units
    velocity_cutoff_hz: float | None = 1000.0   #: VelocityEstimator low-pass; None: raw difference
    bounds: EstimateBounds = EstimateBounds(3.0, 100.0, 25.0)
    friction: FrictionGains | None = None
    #: (4,) the model's Theta = (m_as, m_ap, m_p, I_p), kg and kg m^2: set by ``load_config`` from
    #: the robot section (the mass bounds are multiples of it)
    theta_nominal: np.ndarray | None = None

    def theta_bounds_si(self, n_params: int) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of Theta_hat's first ``n_params`` components (4: the paper's, 6: with
        viscous and Coulomb friction), SI."""
        if self.theta_nominal is None:
            raise ValueError("control.theta_nominal is not set: load the configuration with "
                             "arrowd.config.load_config (it takes the masses from the robot section)")
        b = self.bounds
        high = np.concatenate([b.mass_factor * np.asarray(self.theta_nominal, dtype=float),
                               [b.viscous_max_n_s_per_m, b.coulomb_max_n]])
        return np.zeros(n_params), high[:n_params]


def parse_control(sec: Section) -> ControlConfig:
    pd = sec.section("pd")
    pd_gains = PDGains(kp=pd.float("kp", minval=0.0), kd=pd.float("kd", minval=0.0))
    pd.check_unused()
    s = sec.section("l1")
    l1 = L1Gains(
        lam=s.float("lambda", above=0.0),
        a_m=s.float("a_m", below=0.0),
        theta_b=s.float("theta_b", above=0.0),
        sigma_b=s.float("sigma_b", above=0.0),
        adaptation_gain=s.float("adaptation_gain", above=0.0),
        k=s.float("k", minval=0.0),
        q=s.float("q", above=0.0),
        filter_omega_n=s.float("filter_omega_n", above=0.0),
        filter_zeta=s.float("filter_zeta", above=0.0),
        rt_norm=s.str("rt_norm", "current", choices=RT_NORMS),
        rt_window_s=s.float("rt_window_s", 0.05, above=0.0),
        projection_epsilon=s.float("projection_epsilon", 0.1, above=0.0),
        filter_method=s.str("filter_method", "zoh", choices=("zoh", "tustin")),
    )
    s.check_unused()
    e = sec.section("extended_l1")
    xi = e.vector("xi", 4, minval=0.0)
    e.check_unused()
    f = sec.section("extended_l1_friction", None)
    friction = FrictionGains(xi=f.vector("xi", 6, minval=0.0) if f.has("xi") else np.array(FRICTION_XI),
                             smoothing_m_s=f.float("smoothing_m_s", 1e-3, above=0.0))
    f.check_unused()
    b = sec.section("estimate_bounds", None)
    bounds = EstimateBounds(mass_factor=b.float("mass_factor", 3.0, above=1.0, maxval=100.0),
                            viscous_max_n_s_per_m=b.float("viscous_max_n_s_per_m", 100.0, above=0.0),
                            coulomb_max_n=b.float("coulomb_max_n", 25.0, above=0.0))
    b.check_unused()
    cfg = ControlConfig(
        output_unit_n=sec.float("output_unit_n", above=0.0),
        controller=sec.str("controller", "extended_l1", choices=CONTROLLERS),
        force_limit_n=sec.float("force_limit_n", above=0.0),
        projection=sec.bool("projection", True),
        pd=pd_gains, l1=l1, xi=xi,
        velocity_cutoff_hz=sec.float("velocity_cutoff_hz", 1000.0, above=0.0),
        bounds=bounds, friction=friction,
    )
    sec.check_unused()
    return cfg
