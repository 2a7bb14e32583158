"""Robot models: kinematics and dynamics behind one interface (:class:`RobotModel`).

``load_model(path_or_config)`` builds the layout that ``robot.kinematics`` names; add a layout by
adding it to ``KINEMATICS``.
"""

from __future__ import annotations

from pathlib import Path

from arrowd.model.base import FRICTION_NAMES, THETA_NAMES, RobotModel, friction_columns

#: robot.kinematics name -> (module, class), imported when used
KINEMATICS = {"rail_arms": ("arrowd.model.rail_arms", "RailArmsModel")}


def model_from_robot_config(robot_cfg) -> RobotModel:
    import importlib

    module, cls = KINEMATICS[robot_cfg.kinematics]
    return getattr(importlib.import_module(module), cls)(robot_cfg)


def load_model(source) -> RobotModel:
    """A model from a config file path, a :class:`arrowd.config.Config` or a RobotConfig."""
    from arrowd.config import Config, load_config
    from arrowd.config.robot import RobotConfig

    if isinstance(source, (str, Path)):
        source = load_config(source)
    if isinstance(source, Config):
        source = source.robot
    if not isinstance(source, RobotConfig):
        raise TypeError(f"load_model takes a path, a Config or a RobotConfig, got {type(source).__name__}")
    return model_from_robot_config(source)


__all__ = ["load_model", "RobotModel", "THETA_NAMES", "FRICTION_NAMES", "friction_columns", "KINEMATICS"]
