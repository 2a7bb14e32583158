"""Trajectory preparation in the supervisor: plan, precompute, check every sample before anything
moves (workspace, condition, carriage gap, rail travel, joint speed and acceleration, force)."""

from __future__ import annotations

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory import JointTrajectory, Move
from arrowd.trajectory.plan import joint_block


def check_limits(model, traj: JointTrajectory, safety_cfg, force_limit_n: float, first_sample: int = 0) -> None:
    """Raise TrajectoryError naming the first sample that exceeds a joint speed, acceleration or
    force limit (the force by the model's inverse dynamics with its configured masses);
    ``first_sample``: the index of ``traj``'s row 0 in the whole trajectory (a block of it)."""
    checks = [
        ("joint speed", np.abs(traj.qdot), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(traj.qddot), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", np.abs(np.einsum("kij,j->ki", traj.Y, model.theta_true)), force_limit_n, "N"),
    ]
    for what, values, limit, unit in checks:
        over = values > limit
        if over.any():
            k, i = np.unravel_index(int(np.argmax(over)), over.shape)
            raise TrajectoryError(f"sample {k + first_sample} (t = {traj.t[k]:.4f} s): {what} of joint {i + 1} is "
                                  f"{values[k, i]:.4g} {unit}, above the limit {limit:.4g} {unit}")


def move_to_plan(start, target, duration: float, dt: float):
    """The plan of one move from ``start`` to ``target`` (no rest before, 20 ms after)."""
    from arrowd.trajectory.plan import MovesPlan

    return MovesPlan(np.asarray(start, dtype=float), [Move(tuple(map(float, target)), duration)], dt,
                     rest_before_s=0.0, rest_after_s=0.02)


def plan_move_to(model, start, target, duration: float, dt: float) -> JointTrajectory:
    """:func:`move_to_plan` prepared whole."""
    plan = move_to_plan(start, target, duration, dt)
    return joint_block(model, plan, 0, plan.n_samples)


def moves_plan(start, moves: list, dt: float):
    """The plan of ``moves`` from ``start``: no rest before, 0.25 s between, 0.05 s after."""
    from arrowd.trajectory.plan import MovesPlan

    return MovesPlan(np.asarray(start, dtype=float), moves, dt, rest_before_s=0.0, rest_between_s=0.25,
                     rest_after_s=0.05)


def samples_plan(samples, dt: float, start=None, approach_s: float | None = None):
    """A sampled trajectory on the controller grid; with ``start`` and ``approach_s`` a planned move
    from ``start`` to the first sample comes first (its last sample, the first sample, left out)."""
    from arrowd.trajectory.plan import ConcatPlan, MovesPlan, SamplesPlan

    main = SamplesPlan(samples.t, samples.X, samples.Xdot, samples.Xddot, dt)
    if start is None or approach_s is None:
        return main
    approach = MovesPlan(np.asarray(start, dtype=float), [Move(tuple(map(float, samples.X[0])), approach_s)],
                         dt, rest_before_s=0.0, rest_between_s=0.0, rest_after_s=0.0)
    return ConcatPlan([approach, main], drop_last=[True, False])


def prepare_moves(model, start, moves: list, dt: float) -> JointTrajectory:
    """Moves (targets in SI, rest in s) from ``start``, prepared whole (:func:`moves_plan`)."""
    plan = moves_plan(start, moves, dt)
    return joint_block(model, plan, 0, plan.n_samples)


def prepare_samples(model, samples, dt: float, start=None, approach_s: float | None = None) -> JointTrajectory:
    """A sampled trajectory prepared whole (:func:`samples_plan`)."""
    plan = samples_plan(samples, dt, start, approach_s)
    return joint_block(model, plan, 0, plan.n_samples)


def approach_duration(model, start, target, speed_m_s: float = 0.1, minimum_s: float = 0.5) -> float:
    """A gentle duration for a planned approach: the largest joint travel covered at an average
    ``speed_m_s`` (the quintic's peak is 1.875 times its average), at least ``minimum_s``."""
    dq = np.abs(model.inverse_kinematics(np.asarray(target)) - model.inverse_kinematics(np.asarray(start)))
    return float(max(minimum_s, dq.max() / speed_m_s))
