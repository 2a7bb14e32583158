"""Oracle: the rail-and-arm layout's workspace check and the terms of a desired motion in numpy
(``RailArmsModel.pose_violations``, ``first_violation`` and ``trajectory_terms``, which are the
compiled kernel ``arrowd.model.kernels.rail_arms_terms``, are held to it).

The check is the per-pose rule written plainly (numpy's cond(J_m) by the SVD, the batched form
one pass over the poses); the terms come from the model's separate per-pose methods (its numpy
API: ``inverse_kinematics``, ``inverse_jacobian``, ``regressor``, ``projector``), each evaluated
by its own definition.
"""

from __future__ import annotations

import numpy as np

from arrowd.errors import KinematicsError


def pose_violations(model, X) -> list[tuple[str, str]]:
    """Every limit pose X breaks, as (limit name, sentence)."""
    X = np.asarray(X, dtype=float)
    out: list[tuple[str, str]] = []
    names = ("x", "y", "z", "theta")
    for k in range(4):
        lo, hi = model.box_low[k], model.box_high[k]
        if not lo <= X[k] <= hi:
            unit = "rad" if k == 3 else "m"
            out.append((f"box.{names[k]}", f"pose {names[k]} = {X[k]:.6g} {unit} is outside the "
                                           f"workspace [{lo:.6g}, {hi:.6g}] {unit}"))
    try:
        q = model.inverse_kinematics(X)
    except KinematicsError as exc:
        out.append(("reach", str(exc)))
        return out
    cond = np.linalg.cond(model.inverse_jacobian(X))
    if not cond <= model.max_condition:
        out.append(("condition", f"cond(J_m) = {cond:.4g} exceeds {model.max_condition:.4g}: "
                                 f"too close to a singularity"))
    lo, hi = model.rail_travel
    for i in range(model.n_joints):
        if not lo <= q[i] <= hi:
            out.append(("rail_travel", f"carriage {i + 1} at q = {q[i]:.6g} m is outside its rail "
                                       f"travel [{lo:.6g}, {hi:.6g}] m"))
    for a, b in model.neighbour_pairs:
        gap = q[b] - q[a]
        if gap <= 0:
            out.append(("carriage_order", f"carriages {a + 1} and {b + 1} would swap their order "
                                          f"on the rail (q{a + 1} = {q[a]:.6g}, q{b + 1} = {q[b]:.6g} m)"))
        elif gap < model.min_gap:
            out.append(("carriage_gap", f"carriages {a + 1} and {b + 1} are {gap:.4f} m apart, "
                                        f"less than the minimum {model.min_gap:.4f} m"))
    return out


def bad_samples(model, Xs) -> np.ndarray:
    """(N,) True where pose k breaks a limit, every pose at once."""
    Xs = np.asarray(Xs, dtype=float)
    bad = np.any((Xs < model.box_low) | (Xs > model.box_high), axis=1)
    th = Xs[:, 3, None]
    bx, by, bz = model.attach[:, 0], model.attach[:, 1], model.attach[:, 2]
    dy = Xs[:, 1, None] + np.sin(th) * bx + np.cos(th) * by - model.rail_y
    dz = Xs[:, 2, None] + bz - model.rail_z
    rad = model.length ** 2 - dy ** 2 - dz ** 2
    bad |= np.any(rad <= 0, axis=1)
    ok = ~bad
    if np.any(ok):
        q = model.inverse_kinematics(Xs[ok])
        sv = np.linalg.svd(model.inverse_jacobian(Xs[ok]), compute_uv=False)
        sub = sv[:, 0] / sv[:, -1] > model.max_condition
        lo, hi = model.rail_travel
        sub |= np.any((q < lo) | (q > hi), axis=1)
        gaps = q[:, model.neighbour_pairs[:, 1]] - q[:, model.neighbour_pairs[:, 0]]
        sub |= np.any(gaps < model.min_gap, axis=1)
        bad[np.flatnonzero(ok)[sub]] = True
    return bad


def first_violation(model, Xs) -> tuple[int, str, str] | None:
    """(index, limit, sentence) of the first pose of Xs (N, 4) that breaks a limit, or None."""
    bad = bad_samples(model, Xs)
    if not np.any(bad):
        return None
    i = int(np.argmax(bad))
    limit, message = pose_violations(model, Xs[i])[0]
    return i, limit, message


def trajectory_terms(model, X, Xdot, Xddot) -> tuple[np.ndarray, ...]:
    """(q, qdot, qddot, J_m, Y, R, Y_g, Y_a) of a motion (N, 4), each by its definition."""
    Jm = model.inverse_jacobian(X)
    zero = np.zeros_like(X)
    Yg = model.regressor(X, zero, zero)
    return (model.inverse_kinematics(X), model.joint_velocity(X, Xdot),
            model.joint_acceleration(X, Xdot, Xddot), Jm, model.regressor(X, Xdot, Xddot),
            model.projector(X), Yg, model.regressor(X, zero, Xdot) - Yg)
