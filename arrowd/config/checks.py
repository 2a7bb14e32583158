"""Checks that need more than one section (or the robot model built from one), run once every
section has parsed; each error names the file, the line and the key that is wrong, and what was
expected."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from arrowd.config.reader import Section
from arrowd.errors import ConfigError, KinematicsError
from arrowd.model import model_from_robot_config


def check_across_sections(root: Section, parsed: dict):
    """Validate what no single section can, and return the control section completed with the
    model's Theta (the nominal values the estimate bounds scale).

    - the robot reaches its home pose, and the home pose is inside the workspace;
    - the drives section has one axis per chain of the robot;
    - every drive's ``max_force_n`` (0x6072) is at least ``control.force_limit_n``: else the drive
      clips the command below the limit the controller saturates at (and reports as saturation).
    """
    robot = root.section("robot")
    try:
        model = model_from_robot_config(parsed["robot"])
    except KinematicsError as exc:
        raise robot.error("home_pose", f"the robot cannot reach its home pose: {exc}") from None
    violations = model.pose_violations(np.asarray(parsed["robot"].home_pose, dtype=float))
    if violations:
        raise robot.error("home_pose", f"the home pose must be inside the workspace: {violations[0][1]}")
    control = parsed["control"]
    drives = parsed.get("drives")
    if drives is not None:
        n = model.n_joints
        if len(drives.drives) != n:
            raise ConfigError(f"{drives.axes_where}: {len(drives.drives)} axes, but the robot has {n} "
                              f"chains (robot.chains): expected one drive per chain")
        for d, where in zip(drives.drives, drives.force_where or ("drives",) * n):
            if d.max_force_n < control.force_limit_n:
                raise ConfigError(f"{where}: max_force_n {d.max_force_n:g} N of {d.name} is below "
                                  f"control.force_limit_n {control.force_limit_n:g} N: expected at "
                                  "least the controller's limit")
    return replace(control, theta_nominal=np.array(model.theta_true, dtype=float))
