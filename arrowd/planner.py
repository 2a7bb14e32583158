"""Trajectory preparation in the supervisor: plan, precompute, check every sample before anything
moves (workspace, condition, carriage gap, rail travel, joint speed and acceleration, force)."""

from __future__ import annotations

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory import JointTrajectory, Move
from arrowd.trajectory.plan import joint_block


def check_limits(model, traj: JointTrajectory, safety_cfg, force_limit_n: float, first_sample: int = 0, *,
                 hold_before: bool = True, hold_after: bool = True, compiled: bool = False) -> None:
    """Raise TrajectoryError naming the first sample that exceeds a joint speed, acceleration or
    force limit (the force by the model's inverse dynamics with its configured masses).

    Two sets of values are checked against each limit: the trajectory's own derivatives, and those
    of the reference **as the cycle commands it** (:func:`sampled_reference`): one sample per period,
    held at rest before the first sample and after the last.  A motion shorter than a period, or
    samples that jump, have smooth (even zero) derivatives at the grid points but a sampled
    reference that steps; the second set sees the step whatever the stated duration.

    A block of a longer trajectory (:mod:`arrowd.streaming`): ``first_sample`` is the index of its
    row 0 in the whole, ``hold_before``/``hold_after`` False where the trajectory goes on before
    or after it (the rows without both neighbours are then left to the neighbouring block).
    ``compiled``: the sampled reference's regressor by the model's kernel (as the block's terms).
    """
    force = np.abs(np.einsum("kij,j->ki", traj.Y, model.theta_true))
    checks = [
        ("joint speed", np.abs(traj.qdot), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(traj.qddot), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", force, force_limit_n, "N"),
    ]
    for what, values, limit, unit in checks:
        _refuse_first_over(traj, what, values, limit, unit, "", first_sample)
    v, a, Y = sampled_reference(model, traj, hold_before, hold_after, compiled)
    rate = f" in the reference as the cycle samples it at {1.0 / traj.dt:.0f} Hz"
    end_hint = " (the reference holds the last sample at rest: end the trajectory at rest)" if hold_after else ""
    start_hint = " (the reference starts from rest at the first sample: start it at rest)" if hold_before else ""
    sampled = [
        ("joint speed", np.abs(v), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(a), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", np.abs(np.einsum("kij,j->ki", Y, model.theta_true)), force_limit_n, "N"),
    ]
    for what, values, limit, unit in sampled:
        _refuse_first_over(traj, what, values, limit, unit, rate, first_sample, start_hint, end_hint)


def sampled_reference(model, traj: JointTrajectory, hold_before: bool = True, hold_after: bool = True,
                      compiled: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the cycle commands, differentiated at its own rate: (joint speed (N, n), joint
    acceleration (N, n), regressor (N, n, 4)) of the sample sequence q[0], q[0], q[1], ..., q[N-1],
    q[N-1] (the hold before the first sample and after the last; without ``hold_before`` or
    ``hold_after`` the sequence just starts or ends with the samples: a block of a longer run).

    Sample k's speed is the backward difference (q[k] - q[k-1]) / dt, its acceleration the second
    difference (q[k+1] - 2 q[k] + q[k-1]) / dt^2 (at the last sample, the stop into the hold); the
    regressor is evaluated at X[k] with the central and second differences of the poses.  A row
    without the neighbours it needs gets 0 speed and acceleration and the trajectory's own
    derivatives in the regressor (checked by the first set).  For a motion that is smooth at the
    cycle rate these equal the analytic derivatives to O(dt^2); a step of the reference shows as
    what it is.
    """
    dt = traj.dt
    q, X = traj.q, traj.X
    if hold_before:
        q, X = np.concatenate([q[:1], q]), np.concatenate([X[:1], X])
    if hold_after:
        q, X = np.concatenate([q, q[-1:]]), np.concatenate([X, X[-1:]])
    N = len(traj)
    idx = np.arange(N) + (1 if hold_before else 0)        # row k of traj in the padded sequence
    prev = idx >= 1
    both = prev & (idx + 1 < len(q))
    speed = np.zeros_like(traj.q)
    accel = np.zeros_like(traj.q)
    i, j = idx[prev], idx[both]
    speed[prev] = (q[i] - q[i - 1]) / dt
    accel[both] = (q[j + 1] - 2.0 * q[j] + q[j - 1]) / (dt * dt)
    Xdot = np.array(traj.Xdot)
    Xddot = np.array(traj.Xddot)
    Xdot[both] = (X[j + 1] - X[j - 1]) / (2.0 * dt)
    Xddot[both] = (X[j + 1] - 2.0 * X[j] + X[j - 1]) / (dt * dt)
    if compiled and hasattr(model, "compiled_trajectory_terms"):
        first, terms = model.compiled_trajectory_terms(traj.X, Xdot, Xddot, check_condition=False,
                                                       regressor_only=True)
        if first < 0:                   # (the poses passed the workspace check already)
            return speed, accel, terms[4]
    return speed, accel, model.regressor(traj.X, Xdot, Xddot)


def _refuse_first_over(traj, what, values, limit, unit, how, first_sample=0, start_hint="", end_hint=""):
    over = values > limit
    if not over.any():
        return
    k, i = np.unravel_index(int(np.argmax(over)), over.shape)
    hint = end_hint if k == len(traj) - 1 else start_hint if k == 0 else ""
    raise TrajectoryError(f"sample {k + first_sample} (t = {traj.t[k]:.4f} s): {what} of joint {i + 1}{how} is "
                          f"{values[k, i]:.4g} {unit}, above the limit {limit:.4g} {unit}{hint}")


def size_refusal(safety_cfg, *, duration_s: float | None = None, samples: int | None = None,
                 what: str = "samples") -> str | None:
    """Why a trajectory of this planned duration or this many given samples is refused before it
    is planned (memory and time of the preparation grow with both), or None."""
    if duration_s is not None and not duration_s <= safety_cfg.max_trajectory_s:
        return (f"the trajectory would last {duration_s:.6g} s, above safety.max_trajectory_s = "
                f"{safety_cfg.max_trajectory_s:g} s")
    if samples is not None and samples > safety_cfg.max_samples:
        return f"{samples} {what}, above safety.max_samples = {safety_cfg.max_samples}"
    return None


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
