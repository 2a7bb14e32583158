"""The ARROW model: kinematics round trips, Jacobians against finite differences, dynamics identities."""

import numpy as np
import pytest

from arrowd.errors import KinematicsError, WorkspaceError

# docs/GEOMETRY.md's table of q at X0
Q_AT_X0 = np.array([-0.7770, 0.7770, -0.4971, -0.4971, -0.7770, 0.7770])


def random_poses(model, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(model.box_low, model.box_high, size=(n, 4))


def random_motion(n, seed=1):
    rng = np.random.default_rng(seed)
    Xdot = rng.normal(size=(n, 4)) * [0.5, 0.2, 0.2, 1.0]
    Xddot = rng.normal(size=(n, 4)) * [5.0, 3.0, 3.0, 10.0]
    return Xdot, Xddot


def test_q_at_home_matches_geometry_table(model):
    q = model.inverse_kinematics(model.home_pose)
    np.testing.assert_allclose(q, Q_AT_X0, atol=5e-5)


def test_theta_true_from_masses(model):
    np.testing.assert_allclose(model.theta_true[:3], [10.4, 10.8, 14.2], atol=1e-12)
    assert model.theta_true[3] == pytest.approx(0.23, abs=0.005)


def test_ik_then_fk_returns_the_pose(model):
    for X in random_poses(model, 300):
        q = model.inverse_kinematics(X)
        X_back = model.forward_kinematics(q, guess=model.home_pose)
        np.testing.assert_allclose(X_back, X, atol=1e-9, rtol=0)


def test_batched_ik_equals_per_pose(model):
    Xs = random_poses(model, 20)
    q_batch = model.inverse_kinematics(Xs)
    for X, q in zip(Xs, q_batch):
        np.testing.assert_array_equal(model.inverse_kinematics(X), q)


def test_fk_refuses_unreachable_joint_vector(model):
    q = model.inverse_kinematics(model.home_pose)
    q[0] += 3.0  # arm 1 cannot stretch 3 m
    with pytest.raises(KinematicsError):
        model.forward_kinematics(q, guess=model.home_pose)


def test_inverse_jacobian_against_central_differences(model):
    h = 1e-6
    for X in random_poses(model, 50, seed=3):
        Jm = model.inverse_jacobian(X)
        fd = np.empty((6, 4))
        for k in range(4):
            e = np.zeros(4)
            e[k] = h
            fd[:, k] = (model.inverse_kinematics(X + e) - model.inverse_kinematics(X - e)) / (2 * h)
        np.testing.assert_allclose(Jm, fd, atol=1e-8, rtol=0)


def test_inverse_jacobian_dot_against_differences_along_a_motion(model):
    h = 1e-6
    Xdot, _ = random_motion(50)
    for X, V in zip(random_poses(model, 50, seed=4), Xdot):
        fd = (model.inverse_jacobian(X + h * V) - model.inverse_jacobian(X - h * V)) / (2 * h)
        np.testing.assert_allclose(model.inverse_jacobian_dot(X, V), fd, atol=1e-7, rtol=0)


def test_jq_qdot_equals_jx_xdot(model):
    Xdot, _ = random_motion(50)
    for X, V in zip(random_poses(model, 50, seed=5), Xdot):
        Jq, Jx = model.jacobians(X)
        qdot = model.inverse_jacobian(X) @ V
        np.testing.assert_allclose(Jq @ qdot, Jx @ V, atol=1e-12)
        assert np.count_nonzero(Jq - np.diag(np.diag(Jq))) == 0


def test_inverse_then_forward_dynamics_returns_the_acceleration(model):
    Xdot, Xddot = random_motion(50)
    theta = np.array([12.0, 8.0, 20.0, 0.4])
    for X, V, A in zip(random_poses(model, 50, seed=6), Xdot, Xddot):
        for th in (None, theta):
            force = model.inverse_dynamics(X, V, A, theta=th)
            np.testing.assert_allclose(model.forward_dynamics(X, V, force, theta=th), A,
                                       atol=1e-9, rtol=1e-9)


def test_inverse_dynamics_is_minimum_norm(model):
    """Adding internal forces (null space of J_m^T) does not change the motion but adds norm."""
    X = model.home_pose
    V, A = np.array([0.1, 0, 0, 0.5]), np.array([1.0, 2.0, -1.0, 3.0])
    force = model.inverse_dynamics(X, V, A)
    null = np.linalg.svd(model.inverse_jacobian(X).T)[2][4:]      # 2 internal-force directions
    for direction in null:
        pushed = force + 50.0 * direction
        np.testing.assert_allclose(model.forward_dynamics(X, V, pushed), A, atol=1e-9)
        assert np.linalg.norm(pushed) > np.linalg.norm(force)


def test_regressor_times_theta_equals_inverse_dynamics(model):
    Xdot, Xddot = random_motion(40)
    Xs = random_poses(model, 40, seed=7)
    theta = np.array([9.0, 11.5, 15.0, 0.3])
    Y = model.regressor(Xs, Xdot, Xddot)
    assert Y.shape == (40, 6, 4)
    for k in range(40):
        ma, mp = model.mass_matrices(theta)
        Jm = model.inverse_jacobian(Xs[k])
        qdd = model.joint_acceleration(Xs[k], Xdot[k], Xddot[k])
        rhs = Jm.T @ (ma * qdd) + mp * Xddot[k] - theta[2] * model.gravity_vector()
        expected = np.linalg.pinv(Jm.T) @ rhs
        np.testing.assert_allclose(Y[k] @ theta, expected, atol=1e-9)


def test_projector_properties(model):
    for X in random_poses(model, 30, seed=8):
        R = model.projector(X)
        Jm = model.inverse_jacobian(X)
        np.testing.assert_allclose(R, R.T, atol=1e-13)
        np.testing.assert_allclose(R @ R, R, atol=1e-13)
        np.testing.assert_allclose(Jm.T @ R, Jm.T, atol=1e-13)
        assert np.linalg.matrix_rank(R) == 4
        np.testing.assert_allclose(R, np.linalg.pinv(Jm.T) @ Jm.T, atol=1e-12)


def test_cartesian_error_inverts_a_pose_error(model):
    X = np.array([0.1, 0.02, -0.28, 0.1])
    dX = np.array([1e-5, -2e-5, 3e-5, 1e-4])
    e_q = model.inverse_kinematics(X + dX) - model.inverse_kinematics(X)
    np.testing.assert_allclose(model.joint_to_cartesian_error(X, e_q), dX, rtol=1e-3)


def test_condition_number_over_the_box(model):
    conds = [np.linalg.cond(model.inverse_jacobian(X)) for X in random_poses(model, 200, seed=9)]
    assert 9.1 < min(conds) and max(conds) < 10.2   # docs/GEOMETRY.md: 9.2 .. 10.1


def test_home_pose_is_valid(model):
    assert model.pose_violations(model.home_pose) == []
    model.check_pose(model.home_pose)


@pytest.mark.parametrize("pose, limit", [
    ([0.45, 0.0, -0.30, 0.0], "box.x"),
    ([0.0, 0.10, -0.30, 0.0], "box.y"),
    ([0.0, 0.0, -0.20, 0.0], "box.z"),
    ([0.0, 0.0, -0.30, np.radians(25)], "box.theta"),
])
def test_pose_outside_the_box_names_the_axis(model, pose, limit):
    with pytest.raises(WorkspaceError) as err:
        model.check_pose(np.array(pose))
    assert err.value.limit == limit
    assert limit.split(".")[1] in str(err.value)


def test_unreachable_pose_is_reported(model):
    v = model.pose_violations(np.array([0.0, 0.0, -1.2, 0.0]))
    assert ("reach" in [lim for lim, _ in v])


def test_near_singularity_is_reported(model):
    # z close to -sqrt(L^2 - dy^2) puts the short arms nearly perpendicular to their rails
    z = -np.sqrt(0.61 ** 2 - 0.25 ** 2) + 0.002
    limits = [lim for lim, _ in model.pose_violations(np.array([0.0, 0.0, z - 0.05, 0.0]))]
    assert "condition" in limits


def test_carriages_too_close_are_reported(config_path):
    """Inside the box the closest neighbours are 0.2565 m apart (docs/GEOMETRY.md: about 0.256), so a
    cell with a 0.26 m minimum gap must refuse that pose and name the two carriages."""
    from arrowd.config import config_from_text, load_model

    text = config_path.read_text().replace("carriage_min_gap_m: 0.20", "carriage_min_gap_m: 0.26")
    tight = load_model(config_from_text(text, str(config_path.parent / "tight.yaml")))
    X = np.array([0.2, -0.08, -0.22, 0.175])
    v = dict(tight.pose_violations(X))
    assert list(v) == ["carriage_gap"]
    assert "carriages 1 and 3" in v["carriage_gap"] and "0.2565" in v["carriage_gap"]
    assert load_model(config_path).pose_violations(X) == []


def test_first_violation_finds_the_first_bad_sample(model):
    Xs = np.tile(model.home_pose, (100, 1))
    Xs[:, 0] = np.linspace(0.0, 0.5, 100)
    idx, limit, message = model.first_violation(Xs)
    assert limit == "box.x"
    assert Xs[idx, 0] > 0.40 and Xs[idx - 1, 0] <= 0.40
    assert model.first_violation(Xs[:idx]) is None
