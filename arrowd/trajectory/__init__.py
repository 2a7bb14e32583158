"""Desired motions: Cartesian point-to-point moves and sampled trajectories, in joint space.

A :class:`JointTrajectory` holds, per controller sample k (time ``t[k] = t0 + k dt``), the desired pose
and its derivatives, the joint motion obtained from them by IK and the Jacobians (never by numerical
differentiation), and the terms that depend only on the desired motion, computed once and vectorised:
``Y`` (regressor, eq. 19), ``R`` (projector, eq. 23) and ``Jm`` (inverse Jacobian).

Build one with :func:`plan_moves` (quintic point-to-point moves with rests; :func:`reference_trajectory`
gives docs/PAPER.md's reference run) or :func:`from_samples` (arrays t, X and optionally Xdot, Xddot).
"""

from arrowd.trajectory.joint import JointTrajectory, from_samples, joint_trajectory
from arrowd.trajectory.moves import Move, cartesian_moves, plan_moves, quintic, reference_trajectory

__all__ = ["JointTrajectory", "Move", "plan_moves", "from_samples", "joint_trajectory",
           "reference_trajectory", "cartesian_moves", "quintic"]
