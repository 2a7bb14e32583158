"""Cartesian point-to-point moves: the :class:`Move`, the quintic time law, and docs/PAPER.md's
reference trajectory (the moves only: :mod:`arrowd.trajectory.plan` samples them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Move:
    """A straight move of the pose to ``target`` (x, y, z m, theta rad) in ``duration_s``, then a
    rest of ``rest_after_s`` (None: the planner's default)."""

    target: tuple[float, float, float, float]
    duration_s: float
    rest_after_s: float | None = None


def quintic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s, ds/dtau, d2s/dtau2 of s = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and acceleration at
    both ends), tau in [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    t2 = tau * tau
    s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * t2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


#: docs/PAPER.md's reference moves: (x, y, z) m, theta deg, duration s
REFERENCE_MOVES = (
    ((0.20, 0.00, -0.30), 0.0, 0.6),
    ((0.20, 0.06, -0.25), 0.0, 0.5),
    ((-0.20, 0.06, -0.25), 0.0, 0.9),
    ((-0.20, -0.06, -0.35), 0.0, 0.5),
    ((0.00, 0.00, -0.30), 0.0, 0.6),
    ((0.00, 0.00, -0.30), 15.0, 0.6),
    ((0.15, 0.03, -0.28), -15.0, 0.9),
    ((-0.15, -0.03, -0.32), 10.0, 0.9),
    ((0.00, 0.00, -0.30), 0.0, 0.6),
)


def reference_trajectory(n_moves: int | None = None) -> tuple[np.ndarray, list[Move], dict]:
    """docs/PAPER.md's reference run: (start pose X0, moves, rests as keyword arguments of
    plan_moves).

    0.5 s of rest at X0, 0.25 s after each move but the last, 1.0 s after it: 9.6 s, rotations from
    4.85 s.  ``n_moves`` keeps only the first moves (shorter runs for tests).

    Use: ``plan_moves(model, *reference_trajectory()[:2], dt, **reference_trajectory()[2])``.
    """
    moves = [Move((x, y, z, float(np.radians(th))), T) for (x, y, z), th, T in REFERENCE_MOVES]
    if n_moves is not None:
        moves = moves[:n_moves]
    start = np.array([0.0, 0.0, -0.30, 0.0])
    return start, moves, {"rest_before_s": 0.5, "rest_between_s": 0.25, "rest_after_s": 1.0}
