"""The ``control`` section: controller choice and gains (paper Table 2 by default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arrowd.config.reader import Section
from arrowd.states import CONTROLLER_NAMES as CONTROLLERS

RT_NORMS = ("current", "running_max", "window")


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
class ControlConfig:
    output_unit_n: float        #: newtons per controller output unit (docs/PAPER.md)
    controller: str
    force_limit_n: float
    projection: bool
    pd: PDGains
    l1: L1Gains
    xi: np.ndarray              #: (4,) Xi of eq. 22, in output units
    velocity_cutoff_hz: float | None = 1000.0   #: VelocityEstimator low-pass; None: raw difference
    compiled: bool = True       #: the cycle's math as numba kernels (False: the numpy reference)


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
    cfg = ControlConfig(
        output_unit_n=sec.float("output_unit_n", above=0.0),
        controller=sec.str("controller", "extended_l1", choices=CONTROLLERS),
        force_limit_n=sec.float("force_limit_n", above=0.0),
        projection=sec.bool("projection", True),
        pd=pd_gains, l1=l1, xi=xi,
        velocity_cutoff_hz=sec.float("velocity_cutoff_hz", 1000.0, above=0.0),
        compiled=sec.bool("compiled", True),
    )
    sec.check_unused()
    return cfg
