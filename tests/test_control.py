"""Controller pieces: projection, C(z), predictor discretisation, Lyapunov P, velocity estimator, API."""

import math

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import solve_ivp

from arrowd.config import load_config
from arrowd.control import (
    CONTROLLERS,
    ExtendedL1Controller,
    L1Controller,
    VelocityEstimator,
    lowpass2_coefficients,
    make_controller,
)

from oracles import controllers as oracle
from oracles.filters import BiquadOracle as Biquad
from oracles.projection import projected_euler_step, smooth_projection

DT = 2e-4


@pytest.fixture(scope="module")
def ccfg(config_path):
    return load_config(config_path).control


def test_projection_keeps_estimates_in_bounds_under_adversarial_inputs():
    rng = np.random.default_rng(7)
    bound = np.array([[35.0], [35.0]])
    x = np.zeros((2, 6))
    worst = 0.0
    for k in range(20000):
        # outward pushes of huge size, sign flips and occasional inward kicks
        y = rng.choice([-1.0, 1.0], size=(2, 6)) * 10.0 ** rng.uniform(-2, 9, size=(2, 6))
        if k % 3 == 0:
            y = np.sign(x + 1e-12) * np.abs(y) * 1e3
        projected_euler_step(x, y, DT, bound, 0.1)
        worst = max(worst, float(np.max(np.abs(x))))
    assert worst <= 35.0
    assert worst > 34.0            # the adversary did reach the boundary: the test is not vacuous


def test_projection_is_identity_inside_and_fades_outward_push_at_the_bound():
    b, eps = 35.0, 0.1
    inner = b / math.sqrt(1 + eps)
    assert smooth_projection(np.array([inner * 0.99]), np.array([5.0]), b, eps)[0] == 5.0
    assert smooth_projection(np.array([b]), np.array([5.0]), b, eps)[0] == pytest.approx(0.0, abs=1e-12)
    # halfway through the boundary layer: f = 1/2 at x^2 = (b^2 (1 + eps/2))/(1 + eps)
    x_half = b * math.sqrt((1 + eps / 2) / (1 + eps))
    assert smooth_projection(np.array([x_half]), np.array([4.0]), b, eps)[0] == pytest.approx(2.0)
    # an inward push is never changed, even at the bound
    assert smooth_projection(np.array([b]), np.array([-5.0]), b, eps)[0] == -5.0


def test_c_of_z_matches_c_of_s_step_response():
    w, z = 12.0, 0.7
    b, a = lowpass2_coefficients(w, z, DT, "zoh")
    f = Biquad(b, a, 6)
    n = 10000
    y = np.empty(n)
    for k in range(n):
        y[k] = f.step(np.ones(6))[0]
    t = DT * np.arange(1, n + 1)                       # y[k] is the output at t_{k+1} (ZOH delay)
    _, yc = signal.step(([w * w], [1.0, 2 * z * w, w * w]), T=t)
    assert np.max(np.abs(y - yc)) < 1e-9
    assert y[-1] == pytest.approx(1.0, abs=1e-6)      # DC gain 1
    # Tustin is close but not exact
    bt, at = lowpass2_coefficients(w, z, DT, "tustin")
    ft = Biquad(bt, at, 1)
    yt = np.array([ft.step(np.ones(1))[0] for _ in range(n)])
    assert 1e-6 < np.max(np.abs(yt - signal.step(([w * w], [1, 2 * z * w, w * w]), T=DT * np.arange(n))[1])) < 1e-3


@pytest.mark.parametrize("f_hz, zeta, dt", [(50.0, 0.707, 2e-4), (300.0, 1.0, 2e-4), (5.0, 0.5, 1e-3),
                                            (1000.0, 0.3, 2e-4), (2000.0, 2.0, 2e-4)])
def test_zoh_coefficients_are_scipy_cont2discrete(f_hz, zeta, dt):
    """The ZOH C(z) computed with scipy.linalg.expm (the cycle process does not import
    scipy.signal) equals scipy.signal.cont2discrete's to 1e-12, over a range of bandwidths,
    damping (under, critically and over damped) and periods."""
    w = 2.0 * math.pi * f_hz
    b, a = lowpass2_coefficients(w, zeta, dt, "zoh")
    bd, ad, _ = signal.cont2discrete(([w * w], [1.0, 2.0 * zeta * w, w * w]), dt, method="zoh")
    bd, ad = np.ravel(bd), np.asarray(ad, dtype=float)
    ref_b = np.zeros(3)
    ref_b[3 - bd.size:] = bd
    np.testing.assert_allclose(b, ref_b / ad[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, ad / ad[0], rtol=0, atol=1e-12)


def test_predictor_discretisation_matches_the_continuous_solution(ccfg):
    ctrl = L1Controller(ccfg, DT)
    a = ctrl.a_m - ctrl.k
    assert a == pytest.approx(-6000.0)
    u = np.array([0.3, -2.0, 5.0, 0.0, 1.0, -0.1])
    r0 = np.array([1.0, 0.5, -0.2, 0.0, 0.01, 2.0])
    sol = solve_ivp(lambda t, x: a * x + u, (0, DT), r0, method="Radau", rtol=1e-12, atol=1e-14)
    exact = ctrl._pred_a * r0 + ctrl._pred_b * u
    assert np.max(np.abs(exact - sol.y[:, -1])) < 1e-9
    # forward Euler would ring: factor 1 + a dt = -0.2
    assert 1 + a * DT == pytest.approx(-0.2)


def test_p_solves_the_lyapunov_equation(ccfg):
    ctrl = L1Controller(ccfg, DT)
    A = ccfg.l1.a_m * np.eye(6)
    assert np.allclose(A.T @ ctrl.P + ctrl.P @ A, -np.eye(6), atol=1e-14)
    assert ctrl.P[0, 0] == pytest.approx(1 / 470)
    assert ctrl.P[0, 0] == pytest.approx(21e-4, rel=0.02)     # Table 2 prints the rounding


def test_sigma_hat_follows_a_constant_disturbance_with_the_expected_time_constant(ccfg):
    """Open loop on eq. 12's error model: r_dot = A_m r + Gamma_AD - d with a constant d; sigma_hat
    approaches d with the rate Sigma P / (|A_m| + K) = 0.355 /s (docs/PAPER.md)."""
    from dataclasses import replace

    cfg = replace(ccfg, projection=False)
    ctrl = L1Controller(cfg, DT)
    ctrl.reset(np.zeros(6))
    d = np.full(6, 3.0)
    r = np.zeros(6)
    zero = np.zeros(6)
    T = 1.0
    for _ in range(int(T / DT)):
        out = ctrl.step(zero, r, zero, zero)        # q = q_d: r = qdot
        gad = out.adaptive_n / cfg.output_unit_n   # exact step of r_dot = A_m r + (Gamma_AD - d)
        r = math.exp(ctrl.a_m * DT) * r + (math.expm1(ctrl.a_m * DT) / ctrl.a_m) * (gad - d)
    sig = ctrl.estimates()["sigma_hat"][0]
    rate = ccfg.l1.adaptation_gain * ctrl.P[0, 0] / (abs(ccfg.l1.a_m) + ccfg.l1.k)
    assert rate == pytest.approx(0.355, abs=0.001)
    expected = 3.0 * (1 - math.exp(-rate * T))
    assert sig == pytest.approx(expected, rel=0.1)


def test_rt_norm_modes(ccfg):
    from dataclasses import replace

    vals = [0.1, 0.5, 0.2, 0.05, 0.05, 0.05]
    got = {}
    for mode in ("current", "running_max", "window"):
        c = oracle.L1Controller(replace(ccfg, l1=replace(ccfg.l1, rt_norm=mode, rt_window_s=2 * DT)), DT)
        c.reset(np.zeros(6))
        seq = []
        for k, v in enumerate(vals):
            c._k = k
            seq.append(c._rt(v))
        got[mode] = seq
    assert got["current"] == vals
    assert got["running_max"] == [0.1, 0.5, 0.5, 0.5, 0.5, 0.5]
    assert got["window"] == [0.1, 0.5, 0.5, 0.2, 0.05, 0.05]


def test_velocity_estimator_converges_on_a_quantised_ramp():
    est = VelocityEstimator(DT, 6, 1000.0)
    v_true = np.array([0.1, -0.2, 0.0, 0.35, 1.0, -1.0])
    q0 = np.zeros(6)
    est.reset(q0)
    for k in range(1, 2000):
        q = np.round(v_true * k * DT / 1e-7) * 1e-7
        v = est.update(q)
    assert np.max(np.abs(v - v_true)) < 5e-4          # below one count per period (0.5 mm/s)
    assert est.alpha == pytest.approx(1 - math.exp(-2 * math.pi * 1000 * DT))


#: the controllers' kernels and their numpy oracles, for the tests that hold both to the same facts
MAKERS = {"kernel": make_controller, "oracle": oracle.make_oracle}


@pytest.mark.parametrize("impl", MAKERS)
def test_make_controller_table_and_output_parts(ccfg, impl):
    assert set(CONTROLLERS) == {"pd", "l1", "extended_l1", "extended_l1_friction"}
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", ccfg, DT)
    c = MAKERS[impl]("extended_l1", ccfg, DT)
    assert isinstance(c, ExtendedL1Controller if impl == "kernel" else oracle.ExtendedL1Controller)
    c.reset(np.zeros(6))
    q = np.full(6, -1e-5)
    Y = np.arange(24.0).reshape(6, 4) / 10
    R = np.eye(6)
    out = c.step(q, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), Y, R)
    # first step: Theta_hat = 0, Gamma_AD = 0 (ZOH filter), feedback = A_m lambda e in newtons
    assert np.allclose(out.feedback_n, 235.0 * 725.0 * 1e-5 * 10.0)
    assert np.all(out.adaptive_n == 0) and np.all(out.feedforward_n == 0)
    assert np.allclose(out.force_n, out.feedback_n)
    assert out is c.step(q, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), Y, R)   # reused
    est = c.estimates()
    assert set(est) == {"theta_hat", "sigma_hat", "Theta_hat", "Theta_names"}
    assert est["Theta_names"] == ["m_as", "m_ap", "m_p", "I_p"]
    # Theta_hat_dot = -Xi Y^T r: r < 0 here, so each estimate with a positive regressor column rises
    assert np.all(est["Theta_hat"] > 0)
    # r > 0 would push them below 0: the masses' lower bound holds them there
    c.reset(np.zeros(6))
    for _ in range(3):
        c.step(-q, np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), Y, R)
    est = c.estimates()["Theta_hat"]
    assert np.all(est >= 0.0) and np.all(est < 1e-12)


@pytest.mark.parametrize("impl", MAKERS)
def test_projection_removes_internal_forces_and_saturation_clips(ccfg, model, impl):
    c = MAKERS[impl]("pd", ccfg, DT)
    X = model.home_pose
    R = model.projector(X)
    e = np.array([1e-4, -2e-4, 0.0, 3e-4, 0.0, 1e-4])
    out = c.step(e, np.zeros(6), np.zeros(6), np.zeros(6), None, None, R)
    Jm = model.inverse_jacobian(X)
    assert np.allclose(Jm.T @ out.force_n, Jm.T @ out.feedback_n)     # same platform wrench
    assert np.allclose((np.eye(6) - R) @ out.force_n, 0, atol=1e-9)     # no internal part
    big = c.step(e * 100, np.zeros(6), np.zeros(6), np.zeros(6), None, None, R)
    assert np.max(np.abs(big.force_n)) == ccfg.force_limit_n
    assert big.saturated.any()


@pytest.mark.parametrize("impl", MAKERS)
def test_estimates_into_matches_estimates(impl):
    from arrowd.config import load_config

    from conftest import CONFIG

    cfg = load_config(CONFIG)
    rng = np.random.default_rng(4)
    for name in ("pd", "l1", "extended_l1"):
        c = MAKERS[impl](name, cfg.control, 2e-4, 6)
        q = rng.normal(size=6) * 1e-3
        c.reset(q)
        Y = rng.normal(size=(6, 4))
        for _ in range(50):
            c.step(q + rng.normal(size=6) * 1e-5, rng.normal(size=6) * 1e-3, q, np.zeros(6), np.zeros(6),
                   Y, np.eye(6))
        th, sg, TH = np.full(6, 7.0), np.full(6, 7.0), np.full(4, 7.0)
        c.estimates_into(th, sg, TH)
        e = c.estimates()
        np.testing.assert_array_equal(th, e.get("theta_hat", np.zeros(6)))
        np.testing.assert_array_equal(sg, e.get("sigma_hat", np.zeros(6)))
        np.testing.assert_array_equal(TH, e.get("Theta_hat", np.zeros(4)))
        if name == "extended_l1":
            assert np.any(TH != 0)
