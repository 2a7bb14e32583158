"""Where the home switches' edges can lie when the platform translates along x, for any pose of
the workspace: what bounds the coordinated homing's search (:mod:`arrowd.homing`).

Pure: the model's inverse kinematics on a grid of the workspace, once (when the cycle is built).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SearchGeometry:
    """Where the switch edges of an x translation can lie, for any pose of the workspace.

    Platform x, m: ``edge_lo[i]``..``edge_hi[i]`` that of axis i's edge; ``gap_lo[i, j]``..
    ``gap_hi[i, j]`` axis i's edge minus axis j's (both at the same y, z, theta); ``x_lo``..``x_hi``
    the range the search keeps the platform in (the workspace's x range, narrowed where a carriage
    could otherwise pass its rail travel), ``x_lo_why`` and ``x_hi_why`` which of them bounds it."""

    edge_lo: np.ndarray
    edge_hi: np.ndarray
    gap_lo: np.ndarray
    gap_hi: np.ndarray
    x_lo: float
    x_hi: float
    x_lo_why: str
    x_hi_why: str


#: what the windows of :func:`search_geometry` are widened by: the carriages' lag behind the
#: reference at the approach speed (the edge is taken at the reference's s), and what lies between
#: the grid's points
EDGE_MARGIN_M = 1e-3


def search_geometry(model, robot, points: int = 5, margin_m: float = EDGE_MARGIN_M) -> SearchGeometry:
    """The :class:`SearchGeometry` of ``model`` (its inverse kinematics) and ``robot``
    (:class:`arrowd.config.robot.RobotConfig`: workspace, rail travel, home switches), from a grid
    of ``points`` values of each of y, z and theta over the workspace (its corners included).

    At platform x = 0, carriage i is at f_i(y, z, theta) = q_i(0, y, z, theta); an x translation
    adds x to every carriage, so its switch edge is at x = switch_i - f_i, and it stays on its rail
    while rail_low <= x + f_i <= rail_high."""
    ws = robot.workspace
    grid = np.meshgrid(np.linspace(*ws.y_m, points), np.linspace(*ws.z_m, points),
                       np.linspace(*ws.theta_rad, points), indexing="ij")
    y, z, theta = (g.ravel() for g in grid)
    f = np.asarray(model.inverse_kinematics(np.stack([np.zeros_like(y), y, z, theta], axis=-1)))
    edge = np.asarray(robot.home_switch_m, dtype=float) - f             # (points^3, n)
    gap = edge[:, :, None] - edge[:, None, :]
    rail_lo, rail_hi = robot.rail_travel_m
    low = rail_lo - f.min(axis=0)               # x above which carriage i is past its rail's low end
    high = rail_hi - f.max(axis=0)
    i_lo, i_hi = int(np.argmax(low)), int(np.argmin(high))
    x_lo, lo_why = ws.x_m[0], f"the workspace's x range, {ws.x_m[0]:.3f} m"
    if low[i_lo] > x_lo:
        x_lo, lo_why = float(low[i_lo]), f"axis {i_lo + 1}'s rail travel, x = {low[i_lo]:.3f} m"
    x_hi, hi_why = ws.x_m[1], f"the workspace's x range, {ws.x_m[1]:.3f} m"
    if high[i_hi] < x_hi:
        x_hi, hi_why = float(high[i_hi]), f"axis {i_hi + 1}'s rail travel, x = {high[i_hi]:.3f} m"
    return SearchGeometry(edge.min(axis=0) - margin_m, edge.max(axis=0) + margin_m,
                          gap.min(axis=0) - margin_m, gap.max(axis=0) + margin_m,
                          float(x_lo), float(x_hi), lo_why, hi_why)
