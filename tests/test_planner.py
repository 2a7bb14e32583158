"""Trajectory checks before anything moves: speed, acceleration and force limits name the sample."""

import numpy as np
import pytest

from arrowd.config import load_config
from arrowd.errors import TrajectoryError
from arrowd.planner import approach_duration, check_limits, plan_move_to, prepare_samples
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
    from arrowd.trajfile import make_samples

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
