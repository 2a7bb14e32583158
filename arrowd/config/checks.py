"""Checks that need more than one section (or the robot model built from one), run once every
section has parsed; each error names the file, the line and the key that is wrong."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from arrowd.config.reader import Section


def check_across_sections(root: Section, parsed: dict):
    """Validate what no single section can, and return the control section completed with the
    model's Theta (the nominal values the estimate bounds scale)."""
    from arrowd.errors import KinematicsError
    from arrowd.model import model_from_robot_config

    robot = root.section("robot")
    try:
        model = model_from_robot_config(parsed["robot"])
    except KinematicsError as exc:
        raise robot.error("home_pose", f"the robot cannot reach its home pose: {exc}") from None
    control = replace(parsed["control"], theta_nominal=np.array(model.theta_true, dtype=float))
    return control
