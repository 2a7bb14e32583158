"""The cycle's reference phase on its own (arrowd.loop.reference): no bus, no plant."""

import numpy as np
import pytest

from arrowd.config import load_config, load_model
from arrowd.homing import CoordinatedHoming
from arrowd.loop.reference import Advance, Reference
from arrowd.trajectory import Move, plan_moves

from conftest import ROOT

DT = 2e-4


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(ROOT / "config" / "arrow.yaml")
    model = load_model(cfg)
    traj = plan_moves(model, model.home_pose, [Move((0.05, 0.0, -0.30, 0.0), 0.2)], DT,
                      rest_before_s=0.0, rest_after_s=0.01)
    return cfg, model, traj


def make(cfg, model):
    homing = CoordinatedHoming(cfg.homing, cfg.robot.home_switch_m, DT)
    return Reference(model, homing, DT, cfg.safety.stop_decel_m_s2)


def test_hold_computes_the_pose_terms_once(setup):
    cfg, model, _ = setup
    ref = make(cfg, model)
    X = np.array([0.01, 0.02, -0.28, 0.05])
    ref.hold(X)
    assert ref.mode == "hold"
    np.testing.assert_allclose(ref.q_d, model.inverse_kinematics(X), atol=1e-15)
    np.testing.assert_allclose(ref.R, model.projector(X), atol=1e-15)
    np.testing.assert_array_equal(ref.qdot_d, 0.0)
    q_raw = np.zeros(6)
    assert ref.advance(q_raw, np.zeros(6, dtype=bool)) is Advance.NOTHING
    np.testing.assert_allclose(ref.q_d, model.inverse_kinematics(X), atol=1e-15)


def test_a_trajectory_gives_one_sample_per_period_and_ends_holding_its_last_pose(setup):
    cfg, model, traj = setup
    ref = make(cfg, model)
    sw = np.zeros(6, dtype=bool)
    ref.start_trajectory(traj)
    np.testing.assert_array_equal(ref.q_d, traj.q[0])
    assert ref.advance(None, sw) is Advance.NOTHING            # the cycle that started it keeps sample 0
    np.testing.assert_array_equal(ref.q_d, traj.q[0])
    for k in range(1, len(traj)):
        assert ref.advance(None, sw) is Advance.NOTHING
        np.testing.assert_array_equal(ref.q_d, traj.q[k])
        np.testing.assert_array_equal(ref.Y_d, traj.Y[k])
    assert ref.advance(None, sw) is Advance.TRAJECTORY_DONE
    assert ref.mode == "hold" and ref.traj is None
    np.testing.assert_allclose(ref.X_d, traj.X[-1], atol=1e-15)


def test_periods_skip_the_samples_whose_time_has_passed(setup):
    cfg, model, traj = setup
    ref = make(cfg, model)
    sw = np.zeros(6, dtype=bool)
    ref.start_trajectory(traj)
    ref.advance(None, sw)
    ref.advance(None, sw, periods=5)
    np.testing.assert_array_equal(ref.q_d, traj.q[5])
    assert ref.advance(None, sw, periods=10 ** 6) is Advance.TRAJECTORY_DONE


def test_the_controlled_stop_comes_to_rest_on_the_path(setup):
    cfg, model, _ = setup
    traj = plan_moves(model, model.home_pose, [Move((0.3, 0.0, -0.30, 0.0), 0.8)], DT,
                      rest_before_s=0.0, rest_after_s=0.01)
    ref = make(cfg, model)
    sw = np.zeros(6, dtype=bool)
    ref.start_trajectory(traj)
    for _ in range(len(traj) // 3):
        ref.advance(None, sw)
    v0 = np.max(np.abs(ref.qdot_d))
    assert v0 > 0.1
    ref.stop()
    assert ref.mode == "stopping"
    speeds, n = [], 0
    while (what := ref.advance(None, sw)) is Advance.NOTHING:
        speeds.append(np.max(np.abs(ref.qdot_d)))
        n += 1
        assert n < 10000
    assert what is Advance.TRAJECTORY_DONE and ref.mode == "hold"
    assert speeds[-1] < 1e-3 * v0
    assert max(speeds) <= np.max(np.abs(traj.qdot)) + 1e-12   # never faster than the planned motion
    assert len(speeds) * DT < 1.875 * np.max(np.abs(traj.qdot)) / cfg.safety.stop_decel_m_s2 + 0.01
    # at rest on the planned straight segment, short of its end
    assert traj.X[0][0] < ref.X_d[0] < traj.X[-1][0]
    np.testing.assert_allclose(ref.X_d[1:], traj.X[0][1:], atol=1e-9)
