"""Robot models: kinematics and dynamics behind one interface (:class:`RobotModel`).

``model_from_robot_config(robot)`` builds the layout that ``robot.kinematics`` names; add a layout
by adding it to ``KINEMATICS``.  The models take a parsed ``robot`` section and import nothing of
:mod:`arrowd.config`, whose checks build them (``arrowd.config.load_model``: a model from a file).
"""

from __future__ import annotations

from arrowd.model.base import FRICTION_NAMES, THETA_NAMES, RobotModel, friction_columns
from arrowd.model.rail_arms import RailArmsModel

#: robot.kinematics name -> model class
KINEMATICS: dict[str, type[RobotModel]] = {"rail_arms": RailArmsModel}


def model_from_robot_config(robot_cfg) -> RobotModel:
    """The model of a parsed ``robot`` section (:class:`arrowd.config.robot.RobotConfig`)."""
    return KINEMATICS[robot_cfg.kinematics](robot_cfg)


__all__ = ["model_from_robot_config", "RobotModel", "THETA_NAMES", "FRICTION_NAMES", "friction_columns", "KINEMATICS"]
