"""The checks of a trajectory before anything moves: the given samples or move targets reachable
(:func:`check_reachable`, naming the sample or move as given), its size (:func:`size_refusal`),
and every planned sample within the joint speed, acceleration and force limits
(:func:`check_limits`; the workspace limits are checked as each block is prepared,
:func:`arrowd.trajectory.joint_trajectory`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory.joint import JointTrajectory
from arrowd.trajectory.parse import POSE_COLUMNS, Moves, Samples, TrajectoryFileError


def check_limits(model, traj: JointTrajectory, safety_cfg, force_limit_n: float,
                 first_sample: int = 0, *, hold_before: bool = True,
                 hold_after: bool = True) -> None:
    """Raise TrajectoryError naming the first sample that exceeds a joint speed, acceleration or
    force limit (the force by the model's inverse dynamics with its configured masses).

    Two sets of values are checked against each limit: the trajectory's own derivatives, and those
    of the reference **as the cycle commands it** (:func:`sampled_reference`): one sample per
    period, held at rest before the first sample and after the last.  A motion shorter than a
    period, or samples that jump, have smooth (even zero) derivatives at the grid points but a
    sampled reference that steps; the second set sees the step whatever the stated duration.

    A block of a longer trajectory (:mod:`arrowd.trajectory.stream`): ``first_sample`` is the index
    of its row 0 in the whole, ``hold_before``/``hold_after`` False where the trajectory goes on
    before or after it (the rows without both neighbours are then left to the neighbouring block).
    """
    force = np.abs(np.einsum("kij,j->ki", traj.Y, model.theta_true))
    checks = [
        ("joint speed", np.abs(traj.qdot), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(traj.qddot), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", force, force_limit_n, "N"),
    ]
    for what, values, limit, unit in checks:
        _refuse_first_over(traj, what, values, limit, unit, "", first_sample)
    v, a, Y = sampled_reference(model, traj, hold_before, hold_after)
    rate = f" in the reference as the cycle samples it at {1.0 / traj.dt:.0f} Hz"
    end_hint = (" (the reference holds the last sample at rest: end the trajectory at rest)"
                if hold_after else "")
    start_hint = (" (the reference starts from rest at the first sample: start it at rest)"
                  if hold_before else "")
    sampled = [
        ("joint speed", np.abs(v), safety_cfg.max_joint_speed_m_s, "m/s"),
        ("joint acceleration", np.abs(a), safety_cfg.max_joint_accel_m_s2, "m/s^2"),
        ("force", np.abs(np.einsum("kij,j->ki", Y, model.theta_true)), force_limit_n, "N"),
    ]
    for what, values, limit, unit in sampled:
        _refuse_first_over(traj, what, values, limit, unit, rate, first_sample, start_hint,
                           end_hint)


def sampled_reference(model, traj: JointTrajectory, hold_before: bool = True,
                      hold_after: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    what it is.  The regressor is the model's ``trajectory_terms``' (as the block's terms).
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
    # the poses passed the workspace check as the block was prepared: only the regressor is used
    _, _, terms = model.trajectory_terms(traj.X, Xdot, Xddot, check_condition=False,
                                         regressor_only=True)
    return speed, accel, terms[4]


def _refuse_first_over(traj, what, values, limit, unit, how, first_sample=0, start_hint="",
                       end_hint=""):
    over = values > limit
    if not over.any():
        return
    k, i = np.unravel_index(int(np.argmax(over)), over.shape)
    hint = end_hint if k == len(traj) - 1 else start_hint if k == 0 else ""
    raise TrajectoryError(f"sample {k + first_sample} (t = {traj.t[k]:.4f} s): {what} of joint "
                          f"{i + 1}{how} is {values[k, i]:.4g} {unit}, above the limit "
                          f"{limit:.4g} {unit}{hint}")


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


#: samples checked by one call of the model in :func:`check_reachable`
CHECK_BLOCK = 4096


def first_unreachable(model: Any, Xs: np.ndarray) -> tuple[int, str, str] | None:
    """(index, limit, message) of the first pose of ``Xs`` (n, 4) that ``model.first_violation``
    rejects, else None; :data:`CHECK_BLOCK` poses at a time (the model's check holds each pose's
    regressor)."""
    for k0 in range(0, len(Xs), CHECK_BLOCK):
        bad = model.first_violation(Xs[k0:k0 + CHECK_BLOCK])
        if bad is not None:
            k, limit, message = bad
            return k + k0, limit, message
    return None


def check_reachable(traj: Samples | Moves, model: Any) -> None:
    """Refuse the first sample (or move target) the model rejects (:func:`first_unreachable`),
    naming its line."""
    bad = first_unreachable(model, traj.X if isinstance(traj, Samples) else traj.targets())
    if bad is None:
        return
    k, limit, message = bad
    ln = traj.line_of(k)
    where = f"{traj.source}:{ln}" if ln else traj.source
    label = _sample_label(k, traj.t[k]) if isinstance(traj, Samples) else f"move {k + 1} (target)"
    raise TrajectoryFileError(f"{where}: {label}: {message}", index=k, line=ln, limit=limit)


def check_reachable_chunk(cols: dict[str, np.ndarray], model: Any, first: int,
                          source: str = "upload") -> None:
    """An upload's chunk (checked columns, :func:`arrowd.trajectory.parse.params_to_columns`;
    its sample 0 the upload's sample ``first``) refused as :func:`check_reachable` refuses the
    whole, so that a run of the upload need not check its samples again."""
    bad = first_unreachable(model, np.stack([cols[c] for c in POSE_COLUMNS], axis=1))
    if bad is None:
        return
    k, limit, message = bad
    raise TrajectoryFileError(f"{source}: {_sample_label(first + k, cols['t'][k])}: {message}",
                              index=first + k, limit=limit)


def _sample_label(k: int, t: float) -> str:
    return f"sample {k} (t = {t:.6g} s)"
