"""Trajectory preparation in the supervisor: plan, precompute, check every sample before anything
moves (workspace, condition, carriage gap, rail travel, joint speed and acceleration, force)."""

from __future__ import annotations

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory import JointTrajectory, Move, from_samples, joint_trajectory, plan_moves
from arrowd.trajectory.moves import cartesian_moves


def check_limits(model, traj: JointTrajectory, safety_cfg, force_limit_n: float) -> None:
    """Raise TrajectoryError naming the first sample that exceeds a joint speed, acceleration or
    force limit (the force by the model's inverse dynamics with its configured masses)."""
    checks = [
        ("joint speed", np.abs(traj.qdot), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(traj.qddot), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", np.abs(np.einsum("kij,j->ki", traj.Y, model.theta_true)), force_limit_n, "N"),
    ]
    for what, values, limit, unit in checks:
        over = values > limit
        if over.any():
            k, i = np.unravel_index(int(np.argmax(over)), over.shape)
            raise TrajectoryError(f"sample {k} (t = {traj.t[k]:.4f} s): {what} of joint {i + 1} is "
                                  f"{values[k, i]:.4g} {unit}, above the limit {limit:.4g} {unit}")


def plan_move_to(model, start, target, duration: float, dt: float) -> JointTrajectory:
    return plan_moves(model, np.asarray(start, dtype=float), [Move(tuple(map(float, target)), duration)],
                      dt, rest_before_s=0.0, rest_after_s=0.02)


def _concat(model, parts, dt: float) -> JointTrajectory:
    t, X, Xd, Xdd = [], [], [], []
    t0 = 0.0
    for tt, x, xd, xdd in parts:
        t.append(tt - tt[0] + t0)
        X.append(x)
        Xd.append(xd)
        Xdd.append(xdd)
        t0 = t[-1][-1] + dt
    return joint_trajectory(model, np.concatenate(t), np.concatenate(X), np.concatenate(Xd),
                            np.concatenate(Xdd), dt)


def prepare_moves(model, start, moves: list, dt: float) -> JointTrajectory:
    """Moves (targets in SI, rest in s) from ``start``; no rest before, 0.25 s between, 0.05 s after."""
    return plan_moves(model, np.asarray(start, dtype=float), moves, dt, rest_before_s=0.0,
                      rest_between_s=0.25, rest_after_s=0.05)


def prepare_samples(model, samples, dt: float, start=None, approach_s: float | None = None) -> JointTrajectory:
    """A sampled trajectory resampled onto the controller grid; with ``start`` and ``approach_s`` a
    planned move from ``start`` to the first sample comes first."""
    main = from_samples(model, samples.t, samples.X, samples.Xdot, samples.Xddot, dt)
    if start is None or approach_s is None:
        return main
    ta, Xa, Xda, Xdda = cartesian_moves(np.asarray(start, dtype=float),
                                        [Move(tuple(map(float, samples.X[0])), approach_s)], dt,
                                        rest_before_s=0.0, rest_between_s=0.0, rest_after_s=0.0)
    # the approach ends exactly at the first sample: drop its last sample
    return _concat(model, [(ta[:-1], Xa[:-1], Xda[:-1], Xdda[:-1]),
                           (main.t, main.X, main.Xdot, main.Xddot)], dt)


def approach_duration(model, start, target, speed_m_s: float = 0.1, minimum_s: float = 0.5) -> float:
    """A gentle duration for a planned approach: the largest joint travel covered at an average
    ``speed_m_s`` (the quintic's peak is 1.875 times its average), at least ``minimum_s``."""
    dq = np.abs(model.inverse_kinematics(np.asarray(target)) - model.inverse_kinematics(np.asarray(start)))
    return float(max(minimum_s, dq.max() / speed_m_s))
