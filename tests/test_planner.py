"""Trajectory checks before anything moves: speed, acceleration and force limits name the sample."""

import numpy as np
import pytest

from arrowd.config import load_config
from arrowd.errors import TrajectoryError
from arrowd.trajectory.check import check_limits
from arrowd.trajectory.plan import approach_duration, plan_move_to, prepare_samples

from conftest import CONFIG


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


def test_a_gentle_move_passes(model, cfg):
    tr = plan_move_to(model, model.home_pose, [0.1, 0.02, -0.28, 0.1], 1.0, 2e-4)
    check_limits(model, tr, cfg.safety, cfg.control.force_limit_n)


@pytest.mark.parametrize("duration, what", [(0.08, "joint speed"), (0.12, "joint acceleration")])
def test_a_fast_move_is_refused_naming_the_sample(model, cfg, duration, what):
    from dataclasses import replace

    safety = cfg.safety if what == "joint speed" else replace(cfg.safety, max_joint_speed_m_s=100.0)
    tr = plan_move_to(model, model.home_pose, [0.3, 0.0, -0.30, 0.0], duration, 2e-4)
    with pytest.raises(TrajectoryError, match=what) as err:
        check_limits(model, tr, safety, cfg.control.force_limit_n)
    k = int(str(err.value).split()[1])
    peak = np.abs(tr.qdot if what == "joint speed" else tr.qddot).max(axis=1)
    limit = safety.max_joint_speed_m_s if what == "joint speed" else safety.max_joint_accel_m_s2
    assert peak[k] > limit and np.all(peak[:k] <= limit)   # the first sample over the limit


def test_force_limit_uses_the_inverse_dynamics(model, cfg):
    from dataclasses import replace

    tr = plan_move_to(model, model.home_pose, [0.3, 0.0, -0.30, 0.0], 0.3, 2e-4)
    peak = np.abs(np.einsum("kij,j->ki", tr.Y, model.theta_true)).max()
    relaxed = replace(cfg.safety, max_joint_speed_m_s=100.0, max_joint_accel_m_s2=1e4)
    check_limits(model, tr, relaxed, peak * 1.01)
    with pytest.raises(TrajectoryError, match="force of joint"):
        check_limits(model, tr, relaxed, peak * 0.99)


def test_approach_prepends_a_move_to_the_first_sample(model):
    from arrowd.trajectory.parse import make_samples

    t = np.linspace(0, 1, 11)
    X = np.tile([0.1, 0.0, -0.30, 0.0], (11, 1))
    X[:, 0] += 0.05 * np.sin(np.pi * t) ** 2
    s = make_samples(t, X)
    T = approach_duration(model, model.home_pose, X[0])
    tr = prepare_samples(model, s, 2e-4, model.home_pose, T)
    np.testing.assert_allclose(tr.X[0], model.home_pose, atol=1e-12)
    n_app = int(round(T / 2e-4))
    np.testing.assert_allclose(tr.X[n_app], X[0], atol=1e-9)
    assert np.all(np.diff(tr.t) > 0)
    np.testing.assert_allclose(np.diff(tr.t), 2e-4, rtol=1e-9)


def test_sampled_reference_equals_the_derivatives_of_a_smooth_move(model):
    from arrowd.trajectory.check import sampled_reference

    tr = plan_move_to(model, model.home_pose, [0.1, 0.02, -0.28, 0.1], 0.5, 2e-4)
    v, a, Y = sampled_reference(model, tr)
    assert np.max(np.abs(v - tr.qdot)) < 0.6 * 2e-4 * np.abs(tr.qddot).max()   # backward: half a period
    assert np.max(np.abs(a - tr.qddot)) < 1e-3 * np.abs(tr.qddot).max()
    F, Fs = np.einsum("kij,j->ki", tr.Y, model.theta_true), np.einsum("kij,j->ki", Y, model.theta_true)
    assert np.max(np.abs(Fs - F)) < 1e-3 * np.abs(F).max()


@pytest.mark.parametrize("duration", [1e-4, 2e-4])
def test_a_move_shorter_than_the_limits_allow_is_refused_whatever_its_duration(model, cfg, duration):
    """1.5 mm in 0.1 ms: every grid sample is at rest (the quintic is over between two samples),
    so the analytic derivatives pass; the reference the cycle steps through does not."""
    tr = plan_move_to(model, model.home_pose, [0.0015, 0.0, -0.30, 0.0], duration, 2e-4)
    assert np.abs(tr.qdot).max() == 0.0 and np.abs(tr.qddot).max() == 0.0
    with pytest.raises(TrajectoryError, match="as the cycle samples it at 5000 Hz") as err:
        check_limits(model, tr, cfg.safety, cfg.control.force_limit_n)
    assert "joint speed" in str(err.value) or "joint acceleration" in str(err.value)


def test_samples_that_end_at_speed_are_refused_at_the_stop(model, cfg):
    """The cycle holds the last sample: a trajectory that ends moving stops in one period."""
    from arrowd.trajectory import from_samples

    t = np.array([0.0, 0.5, 1.0])
    X = np.tile(model.home_pose, (3, 1))
    X[:, 0] = [0.0, 0.01, 0.02]
    Xd = np.zeros((3, 4))
    Xd[:, 0] = [0.0, 0.02, 0.02]                 # from rest, 20 mm/s still at the end
    tr = from_samples(model, t, X, Xd, np.zeros((3, 4)), 2e-4)
    # 20 mm/s in one period is about 100 m/s^2 at the carriages
    with pytest.raises(TrajectoryError, match="end the trajectory at rest") as err:
        check_limits(model, tr, cfg.safety, cfg.control.force_limit_n)
    assert f"sample {len(tr) - 1} " in str(err.value) and "joint acceleration" in str(err.value)


def test_the_sampled_force_is_checked_too(model, cfg):
    from dataclasses import replace

    tr = plan_move_to(model, model.home_pose, [0.0015, 0.0, -0.30, 0.0], 1e-4, 2e-4)
    relaxed = replace(cfg.safety, max_joint_speed_m_s=1e3, max_joint_accel_m_s2=1e6)
    with pytest.raises(TrajectoryError, match="force of joint .* as the cycle samples it"):
        check_limits(model, tr, relaxed, cfg.control.force_limit_n)


def test_sizes_are_bounded_before_planning(cfg):
    from arrowd.trajectory.check import size_refusal

    assert size_refusal(cfg.safety, duration_s=9.6, samples=1000) is None
    assert size_refusal(cfg.safety, duration_s=3600.0) is None
    assert "above safety.max_trajectory_s = 3600 s" in size_refusal(cfg.safety, duration_s=3600.5)
    assert "above safety.max_trajectory_s" in size_refusal(cfg.safety, duration_s=float("nan"))
    assert size_refusal(cfg.safety, samples=1000001) == "1000001 samples, above safety.max_samples = 1000000"


def test_a_run_s_plan_is_its_moves_or_its_samples_with_the_approach_asked_for(model):
    """``run_plan``, the plan step of a run request: moves from the held pose with the daemon's
    rests; samples as given, or after a planned approach (then their first sample follows it)."""
    from arrowd.trajectory.parse import make_samples, params_to_moves
    from arrowd.trajectory.plan import moves_plan, run_plan, samples_plan

    start = np.asarray(model.home_pose, dtype=float)
    moves = params_to_moves([{"to": [0.1, 0.0, -0.30, 0.0], "duration": 0.5},
                             {"to": [0.0, 0.0, -0.30, 0.0], "duration": 0.5, "rest": 0.1}])
    got, want = run_plan(model, moves, start, 2e-4), moves_plan(start, moves.to_moves(), 2e-4)
    assert got.n_samples == want.n_samples == int(round((0.5 + 0.25 + 0.5 + 0.1) / 2e-4)) + 1
    for a, b in zip(got.cartesian(0, got.n_samples), want.cartesian(0, want.n_samples)):
        np.testing.assert_array_equal(a, b)
    t = np.linspace(0, 1, 11)
    X = np.tile([0.1, 0.0, -0.30, 0.0], (11, 1))
    s = make_samples(t, X)
    plain = run_plan(model, s, start, 2e-4)
    assert plain.n_samples == samples_plan(s, 2e-4).n_samples == 5001
    np.testing.assert_array_equal(plain.cartesian(0, 1)[1][0], X[0])
    ahead = run_plan(model, s, start, 2e-4, approach=True)
    n_app = int(round(approach_duration(model, start, X[0]) / 2e-4))
    assert ahead.n_samples == n_app + 5001
    np.testing.assert_array_equal(ahead.cartesian(0, 1)[1][0], start)
    np.testing.assert_allclose(ahead.cartesian(n_app, n_app + 1)[1][0], X[0], atol=1e-12)
