"""What the live view draws, as numbers: where the carriages, the arms' ends and the platform are
for a telemetry row, from the configuration's ``robot`` section (so that another robot built like
ARROW, rails parallel to x and fixed-length arms, draws right), and the tracking figures of the
channel ``/arrow/tracking``.  Pure numpy in SI units; :mod:`arrowd.live.channels` and
:mod:`arrowd.live.wire` turn it into Foxglove messages.

Frames: ``world`` (x along the rails, z up: docs/GEOMETRY.md), ``platform`` at the pose
(x, y, z, theta about z), ``carriage_i`` at A_i = (q_i, y_i, z_i).  The measured pose is the
desired pose less the Cartesian error of eq. 25 (``arrowd.metrics.cartesian_errors``, as
``arrowctl report`` computes it): the robot has no external sensor, and an iterative forward
kinematics per live period would cost the supervisor more than the view is worth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from arrowd.config.robot import RobotConfig
from arrowd.metrics import cartesian_errors


@dataclass(frozen=True, eq=False)
class RobotDrawing:
    """The fixed parts of the robot, from its configuration."""

    rail_names: tuple[str, ...]        #: one per rail
    rail_yz: np.ndarray                #: (rails, 2) y, z of each rail line, m
    rail_travel: tuple[float, float]   #: x range a carriage travels, m
    chain_rail_yz: np.ndarray          #: (n, 2) y, z of each chain's rail, m
    attach: np.ndarray                 #: (n, 3) b_i in the platform frame, m
    parallelogram: np.ndarray          #: (n,) bool: the chain's arm is a parallelogram
    carriage_length: float             #: m, along x
    platform_half: np.ndarray          #: (3,) half extents of the platform's box, m

    @property
    def n_joints(self) -> int:
        return self.attach.shape[0]


def robot_drawing(robot: RobotConfig) -> RobotDrawing:
    """The drawing of ``robot`` (the ``robot`` section as parsed)."""
    rails: dict[str, tuple[float, float]] = {}
    for c in robot.chains:
        rails.setdefault(c.rail, (c.rail_y_m, c.rail_z_m))
    attach = np.array([c.attach_m for c in robot.chains], dtype=float)
    # the platform: the box around its attachment points (at least 2 cm thick)
    half = np.maximum(np.max(np.abs(attach), axis=0), 0.01)
    return RobotDrawing(
        rail_names=tuple(rails), rail_yz=np.array(list(rails.values()), dtype=float),
        rail_travel=tuple(robot.rail_travel_m),
        chain_rail_yz=np.array([[c.rail_y_m, c.rail_z_m] for c in robot.chains], dtype=float),
        attach=attach, parallelogram=np.array([c.arm == "parallelogram" for c in robot.chains]),
        carriage_length=float(robot.carriage_length_m), platform_half=half)


def carriages(drawing: RobotDrawing, q: np.ndarray) -> np.ndarray:
    """A_i (..., n, 3) for the carriage positions ``q`` (..., n)."""
    q = np.asarray(q, dtype=float)
    out = np.empty(q.shape + (3,))
    out[..., 0] = q
    out[..., 1:] = drawing.chain_rail_yz
    return out


def attachments(drawing: RobotDrawing, pose: np.ndarray) -> np.ndarray:
    """B_i = p + Rz(theta) b_i (..., n, 3) at ``pose`` (..., 4): x, y, z, theta."""
    pose = np.asarray(pose, dtype=float)
    c, s = np.cos(pose[..., 3:4]), np.sin(pose[..., 3:4])
    b = drawing.attach
    out = np.empty(pose.shape[:-1] + b.shape)
    out[..., 0] = pose[..., 0:1] + c * b[:, 0] - s * b[:, 1]
    out[..., 1] = pose[..., 1:2] + s * b[:, 0] + c * b[:, 1]
    out[..., 2] = pose[..., 2:3] + b[:, 2]
    return out


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation by ``theta`` about z."""
    return 0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0)


def measured_poses(model, xd: np.ndarray, qd: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(poses (N, 4), Cartesian errors e_c (N, 4)) of rows: X = X_d - e_c, e_c of eq. 25."""
    ec = cartesian_errors(model, xd, qd, q)
    return xd - ec, ec


class RunningRms:
    """RMS_J (eq. 26) of the rows added since :meth:`reset` (every row, not only the live
    view's): the sum of each joint's squared errors and the row count."""

    def __init__(self, n_joints: int):
        self.sum_sq = np.zeros(n_joints)
        self.rows = 0

    def reset(self) -> None:
        self.sum_sq[:] = 0.0
        self.rows = 0

    def add(self, qd: np.ndarray, q: np.ndarray) -> None:
        e = qd - q
        self.sum_sq += np.einsum("ij,ij->j", e, e)
        self.rows += e.shape[0]

    @property
    def rms_j_m(self) -> float:
        return float(np.sqrt(np.sum(self.sum_sq) / self.rows)) if self.rows else 0.0


__all__ = ["RobotDrawing", "robot_drawing", "carriages", "attachments", "yaw_quaternion",
           "measured_poses", "RunningRms"]
