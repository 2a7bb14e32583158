"""Desired motions, from a request to the cycle: Cartesian point-to-point moves and sampled
trajectories, in joint space.

A :class:`JointTrajectory` holds, per controller sample k (time ``t[k] = t0 + k dt``), the desired
pose and its derivatives, the joint motion obtained from them by IK and the Jacobians (never by
numerical differentiation), and the terms that depend only on the desired motion, computed once and
vectorised: ``Y`` (regressor, eq. 19), ``R`` (projector, eq. 23) and ``Jm`` (inverse Jacobian).

Build one with :func:`plan_moves` (quintic point-to-point moves with rests;
:func:`reference_trajectory` gives docs/PAPER.md's reference run) or :func:`from_samples` (arrays t,
X and optionally Xdot, Xddot).

The daemon takes a ``run`` request through one module per step:

- :mod:`~arrowd.trajectory.parse`: the given samples or moves checked and filled to SI
  (:mod:`~arrowd.trajectory.files` reads them from a file, :mod:`~arrowd.trajectory.uploads` joins
  an upload's chunks);
- :mod:`~arrowd.trajectory.plan`: the plan of the motion (small whatever its length), evaluated on
  any range of samples (:mod:`~arrowd.trajectory.moves`, :mod:`~arrowd.trajectory.splines`,
  :mod:`~arrowd.trajectory.joint`: the time laws and the per-sample terms);
- :mod:`~arrowd.trajectory.check`: reachability, size, joint speed, acceleration and force;
- :mod:`~arrowd.trajectory.stream`: the plan prepared and checked in blocks into the ring of shared
  memory the cycle reads (:mod:`~arrowd.trajectory.ring`, both sides of it).
"""

from arrowd.trajectory.joint import JointTrajectory, joint_trajectory
from arrowd.trajectory.moves import Move, quintic, reference_trajectory
from arrowd.trajectory.plan import cartesian_moves, from_samples, plan_moves

__all__ = ["JointTrajectory", "Move", "plan_moves", "from_samples", "joint_trajectory",
           "reference_trajectory", "cartesian_moves", "quintic"]
