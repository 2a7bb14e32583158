"""Bounded, frozen and reset adaptation of the extended controllers (Theta_hat): each estimate stays
in its configured interval, does not move while a drive saturates or the daemon is in a fault,
and ``reset`` starts it again; the kernels and their numpy oracles alike, and in the cycle on the
soft plant."""

import numpy as np
import pytest

from arrowd.config import load_config
from arrowd.control import make_controller

from conftest import CONFIG
from oracles.controllers import make_oracle

DT = 2e-4
EXTENDED = ("extended_l1", "extended_l1_friction")
#: the controllers' kernels and their numpy oracles
MAKERS = {"kernel": make_controller, "oracle": make_oracle}


@pytest.fixture(scope="module")
def ccfg():
    return load_config(CONFIG).control


def _bounds_si(c):
    return c.theta_low_u * c.unit_n, c.theta_high_u * c.unit_n


def test_the_intervals_come_from_the_model_and_the_config(ccfg, model):
    low, high = ccfg.theta_bounds_si(6)
    np.testing.assert_array_equal(low, 0.0)
    np.testing.assert_allclose(high[:4], 3.0 * model.theta_true)       # estimate_bounds.mass_factor
    np.testing.assert_allclose(high[4:], [100.0, 25.0])                 # viscous, Coulomb maxima
    c = make_controller("extended_l1", ccfg, DT)
    np.testing.assert_allclose(_bounds_si(c)[1], 3.0 * model.theta_true)


@pytest.mark.parametrize("impl", MAKERS)
@pytest.mark.parametrize("name", EXTENDED)
def test_estimates_driven_outward_stop_at_their_bounds(ccfg, name, impl):
    """A constant error that keeps pushing every estimate up (r < 0, positive regressor columns):
    they rise to their upper bounds and stay there; pushed down, they stop at 0 (a force limit out
    of the way: saturation would freeze them first)."""
    from dataclasses import replace

    c = MAKERS[impl](name, replace(ccfg, force_limit_n=1e7), DT)
    c.reset(np.zeros(6))
    Y = np.full((6, 4), 40.0)
    qdot_d = np.full(6, 0.05)                        # positive friction columns too
    low, high = _bounds_si(c)
    for sign, bound in ((-1.0, high), (1.0, low)):
        q = np.full(6, sign * 1e-5)
        for k in range(60000):
            out = c.step(q, qdot_d, np.zeros(6), qdot_d, np.zeros(6), Y, np.eye(6))
            est = c.estimates()["Theta_hat"]
            assert np.all(est >= low) and np.all(est <= high), (k, est)
            if np.allclose(est, bound, rtol=0.0, atol=1e-3 * high.max()):
                break
        else:
            raise AssertionError(f"did not reach the bound {bound}: {est}")
        assert not out.saturated.any()
        for _ in range(200):                         # held at the bound, never beyond
            c.step(q, qdot_d, np.zeros(6), qdot_d, np.zeros(6), Y, np.eye(6))
            est = c.estimates()["Theta_hat"]
            assert np.all(est >= low) and np.all(est <= high)


@pytest.mark.parametrize("impl", MAKERS)
@pytest.mark.parametrize("name", EXTENDED)
def test_no_adaptation_while_saturated_or_frozen(ccfg, name, impl):
    c = MAKERS[impl](name, ccfg, DT)
    c.reset(np.zeros(6))
    Y = np.full((6, 4), 1.0)
    qdot_d = np.full(6, 0.01)
    args = (qdot_d, np.zeros(6), qdot_d, np.zeros(6), Y, np.eye(6))
    for _ in range(50):
        c.step(np.full(6, -1e-5), *args)
    before = c.estimates()["Theta_hat"].copy()
    assert np.all(before > 0)
    out = c.step(np.full(6, -1e-2), *args)           # 10 mm: the command saturates
    assert out.saturated.all()
    np.testing.assert_array_equal(c.estimates()["Theta_hat"], before)
    c.freeze(True)                                   # the daemon in a fault
    for _ in range(20):
        out = c.step(np.full(6, -1e-5), *args)
        assert not out.saturated.any()
    np.testing.assert_array_equal(c.estimates()["Theta_hat"], before)
    c.freeze(False)
    c.step(np.full(6, -1e-5), *args)
    assert np.all(c.estimates()["Theta_hat"] > before)


# ------------------------------------------------------------------ in the cycle, on the soft plant
@pytest.mark.parametrize("name", EXTENDED)
def test_a_following_error_during_the_reference_run_freezes_the_bounded_estimates(name):
    """The runaway of issue 11: a following-error fault during the reference trajectory (carriage
    3 jams: ``blocked``; a slipped encoder, as issue 11 found it, is an inconsistent encoder now
    and quick-stops), then the controlled stop and the hold, the forces saturated; the
    platform mass estimate used to climb without end (13.8 kg to 1.3e5 kg).  Now the estimates stay
    in their intervals at every cycle, do not move from the fault on, and ``reset`` zeroes them."""
    from arrowd.trajectory import plan_moves, reference_trajectory

    from cyclehelp import enable_and_hold, plant_cycle, reply, run_until

    cyc, plant, hw = plant_cycle(f"control:\n  controller: {name}\n"
                                 "safety:\n  saturation_time_s: 0.5\n")   # the jam: a following error first
    enable_and_hold(cyc, plant)
    ctrl = cyc.controller
    assert ctrl.name == name
    low, high = _bounds_si(ctrl)
    _, moves, _ = reference_trajectory(3)
    tr = plan_moves(cyc.model, cyc.pose, moves, cyc.dt, rest_before_s=0.0, rest_between_s=0.25,
                    rest_after_s=0.05)
    rid = cyc.submit("run", trajectory=tr)
    cyc.step()
    assert reply(cyc, rid)[1]

    def in_bounds():
        est = ctrl.estimates()["Theta_hat"]
        assert np.all(est >= low) and np.all(est <= high), est
        return est

    for _ in range(int(0.9 / cyc.dt)):
        cyc.step()
        in_bounds()
    assert cyc.state == "running"
    hw.plant.add_fault("blocked", drive=3)
    run_until(cyc, lambda c: c.state == "fault", 1000)
    assert cyc.fault.kind == "following_error" and cyc.reference.mode == "stopping"
    at_fault = in_bounds().copy()
    saturated = 0
    for _ in range(int(1.5 / cyc.dt)):
        cyc.step()
        np.testing.assert_array_equal(in_bounds(), at_fault)
        saturated += bool(cyc.out is not None and cyc.out.saturated.any())
    assert cyc.reference.mode == "hold" and cyc.state == "fault"
    assert saturated > 100                   # the scenario saturates the drives, as it did
    block = cyc.status.views["Theta_hat"][:ctrl.n_params]
    np.testing.assert_array_equal(block, at_fault)          # what status and telemetry show
    rid = cyc.submit("reset")
    cyc.step()
    assert reply(cyc, rid)[1] and cyc.state == "disabled"
    assert np.all(ctrl.estimates()["Theta_hat"] == 0.0)
    assert not ctrl.frozen


@pytest.mark.parametrize("impl", MAKERS)
def test_the_friction_feedforward_is_the_models_friction_regressor(ccfg, model, impl):
    """extended_l1_friction's feedforward is [Y_d | Y_f] Theta_hat with Y_f the model's friction
    columns at the desired motion (RobotModel.friction_regressor)."""
    from arrowd.trajectory import Move, plan_moves

    tr = plan_moves(model, model.home_pose, [Move((0.1, 0.02, -0.28, 0.1), 0.4)], DT,
                    rest_before_s=0.0, rest_after_s=0.0)
    Yf = model.friction_regressor(tr.X, tr.Xdot, ccfg.friction.smoothing_m_s)
    np.testing.assert_allclose(Yf[..., 0], tr.qdot, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Yf[..., 1], np.tanh(tr.qdot / 1e-3), rtol=1e-12, atol=1e-15)
    c = MAKERS[impl]("extended_l1_friction", ccfg, DT)
    c.reset(tr.q[0])
    theta_si = np.array([10.0, 11.0, 14.0, 0.2, 20.0, 5.0])
    c.Theta_hat_u[:] = theta_si / c.unit_n
    k = len(tr) // 3
    out = c.step(tr.q[k], tr.qdot[k], tr.q[k], tr.qdot[k], tr.qddot[k], tr.Y[k], tr.R[k])
    expected = tr.Y[k] @ theta_si[:4] + Yf[k] @ theta_si[4:]
    np.testing.assert_allclose(out.feedforward_n, expected, rtol=1e-12)
    assert np.abs(Yf[k] @ theta_si[4:]).min() > 10.0     # the friction part is there (N)
