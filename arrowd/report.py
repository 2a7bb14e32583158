"""Plain-text summaries of a model, for ``--check`` and the demo."""

from __future__ import annotations

import numpy as np

from arrowd.model.base import THETA_NAMES, RobotModel


def model_summary(model: RobotModel, X: np.ndarray | None = None) -> str:
    X = model.home_pose if X is None else np.asarray(X, dtype=float)
    q = model.inverse_kinematics(X)
    Jm = model.inverse_jacobian(X)
    tau_g = model.inverse_dynamics(X, np.zeros(4), np.zeros(4))
    lines = [f"pose X = ({X[0]:+.4f} m, {X[1]:+.4f} m, {X[2]:+.4f} m, {np.degrees(X[3]):+.2f} deg)",
             f"cond(J_m) = {np.linalg.cond(Jm):.3f}",
             "joint   q (m)      J_m row (x, y, z, theta)                  gravity force (N)"]
    for i in range(model.n_joints):
        row = "  ".join(f"{v:+8.4f}" for v in Jm[i])
        lines.append(f"  q{i + 1}  {q[i]:+9.4f}   {row}   {tau_g[i]:+9.2f}")
    lines.append("Theta: " + ", ".join(f"{n} = {v:.4g}" for n, v in zip(THETA_NAMES, model.theta_true)))
    return "\n".join(lines)
