"""Trajectories: quintic moves, the reference run, joint-space conversion, resampling."""

import numpy as np
import pytest

from arrowd.errors import TrajectoryError
from arrowd.trajectory import Move, from_samples, plan_moves, quintic, reference_trajectory

DT = 2e-4


@pytest.fixture(scope="module")
def ref(model):
    start, moves, rests = reference_trajectory()
    return plan_moves(model, start, moves, DT, **rests)


def test_quintic_boundary_conditions():
    s, ds, dds = quintic(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(s, [0, 0.5, 1]) and np.allclose(ds[[0, 2]], 0) and np.allclose(dds, 0)
    assert ds[1] == pytest.approx(1.875)


def test_reference_trajectory_timing(ref):
    assert len(ref) == 48001 and ref.duration_s == pytest.approx(9.6)
    first_rot = ref.t[np.argmax(np.abs(ref.X[:, 3]) > 0)]
    assert first_rot == pytest.approx(4.85, abs=DT)
    assert np.all(ref.X[ref.t < 0.5] == ref.X[0])
    assert np.allclose(ref.X[-1], [0, 0, -0.30, 0])
    k = int(round((0.5 + 0.6) / DT))
    assert np.allclose(ref.X[k], [0.20, 0.0, -0.30, 0.0]) and np.allclose(ref.Xdot[k], 0)


def test_q_d_matches_ik_and_derivatives_match_finite_differences(model, ref):
    idx = np.arange(0, len(ref), 997)
    assert np.allclose(ref.q[idx], model.inverse_kinematics(ref.X[idx]), atol=1e-14)
    fd = (ref.q[2:] - ref.q[:-2]) / (2 * DT)
    assert np.max(np.abs(fd - ref.qdot[1:-1])) < 1e-5 * np.max(np.abs(ref.qdot))
    fdd = (ref.qdot[2:] - ref.qdot[:-2]) / (2 * DT)
    # the quintic's jerk jumps at the ends of each move: the central difference is off by about
    # jerk * dt / 2 there (1e-3 relative); a wrong Jdot_m Xdot term would be off by ~ v^2 / L ~ 0.5
    assert np.max(np.abs(fdd - ref.qddot[1:-1])) < 2e-3 * np.max(np.abs(ref.qddot))


def test_per_sample_terms_match_the_model(model, ref):
    for k in (0, 7000, 30000, 41234):
        X, Xd, Xdd = ref.X[k], ref.Xdot[k], ref.Xddot[k]
        assert np.allclose(ref.Y[k], model.regressor(X, Xd, Xdd), atol=1e-12)
        assert np.allclose(ref.R[k], model.projector(X), atol=1e-12)
        assert np.allclose(ref.Jm[k], model.inverse_jacobian(X), atol=1e-14)
        q_d, qdot_d, qddot_d, Y, R = ref.sample(k)
        assert Y is not None and np.shares_memory(Y, ref.Y)
    assert not ref.Y.flags.writeable


def test_from_samples_reproduces_a_planned_trajectory(model, ref):
    step = 50                                    # 100 Hz samples of the 5 kHz plan
    sub = slice(None, None, step)
    tr = from_samples(model, ref.t[sub], ref.X[sub], ref.Xdot[sub], ref.Xddot[sub], DT)
    assert len(tr) == len(ref)
    assert np.max(np.abs(tr.q - ref.q)) < 1e-6
    assert np.max(np.abs(tr.qdot - ref.qdot)) < 1e-4
    # with positions only, a spline: close, and its derivatives are consistent
    trx = from_samples(model, ref.t[sub], ref.X[sub], dt=DT)
    assert np.max(np.abs(trx.q - ref.q)) < 5e-5
    fd = (trx.q[2:] - trx.q[:-2]) / (2 * DT)
    assert np.max(np.abs(fd - trx.qdot[1:-1])) < 1e-3


def test_refuses_poses_outside_the_workspace(model):
    with pytest.raises(TrajectoryError, match="sample"):
        plan_moves(model, model.home_pose, [Move((0.6, 0.0, -0.30, 0.0), 0.5)], DT)
    with pytest.raises(TrajectoryError, match="increase strictly"):
        from_samples(model, [0.0, 0.1, 0.1], np.tile(model.home_pose, (3, 1)))


def test_time_scaled_regressor_parts_are_exact(model):
    """Yg + sigma^2 (Y - Yg) + sigma' Ya equals the regressor of the path run at time scale sigma."""
    from arrowd.trajectory import Move, plan_moves

    tr = plan_moves(model, model.home_pose, [Move((0.1, 0.03, -0.27, 0.2), 0.4)], 2e-4,
                    rest_before_s=0.0, rest_after_s=0.0)
    for k in (100, 700, 1500):
        for sigma, sigma_dot in ((0.7, -3.0), (0.2, -1.0), (1.0, 0.0)):
            V = sigma * tr.Xdot[k]
            A = sigma ** 2 * tr.Xddot[k] + sigma_dot * tr.Xdot[k]
            exact = model.regressor(tr.X[k], V, A)
            parts = tr.Yg[k] + sigma ** 2 * (tr.Y[k] - tr.Yg[k]) + sigma_dot * tr.Ya[k]
            np.testing.assert_allclose(parts, exact, atol=1e-10)
