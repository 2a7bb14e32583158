"""Configuration: YAML files loaded into validated, frozen dataclasses.

``load_config(path)`` reads every section the file has; a wrong type, a missing or unknown key, an
array of the wrong shape or a value out of range raises :class:`arrowd.errors.ConfigError` naming the
file, the line, the key path and what was expected.  Each section has its own parser module; add a
section by adding it to ``SECTIONS``.  A section that another package owns (``plant``: the soft
plant's, parsed by ``sim_plant.config``) is parsed by the parser that package registers
(:mod:`arrowd.plugins`, entry point group ``arrowd.config_section``); with no such package
installed it stays the raw :class:`Section`, unchecked.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from arrowd.config.bus import parse_buses, parse_drives
from arrowd.config.checks import check_across_sections
from arrowd.config.control import ControlConfig, parse_control
from arrowd.config.daemon import parse_daemon, parse_homing, parse_loop, parse_safety
from arrowd.config.live import parse_live
from arrowd.config.reader import Section, load_yaml, parse_yaml
from arrowd.config.robot import RobotConfig, parse_robot
from arrowd.config.trajectory import parse_trajectory
from arrowd.config.tune import apply_overrides, check_paths as check_tune_paths, parse_tune
from arrowd.errors import ConfigError
from arrowd.model import RobotModel, model_from_robot_config
from arrowd.plugins import config_section_parser


def _provided(name: str) -> Callable[[Section], Any]:
    """The parser of section ``name`` that an installed package provides (none: the raw section)."""
    def parse(sec: Section) -> Any:
        parser = config_section_parser(name)
        return sec if parser is None else parser(sec)
    return parse


#: section name -> (parser, required)
SECTIONS: dict[str, tuple[Callable[[Section], Any], bool]] = {
    "robot": (parse_robot, True),
    "control": (parse_control, True),
    "loop": (parse_loop, False),
    "safety": (parse_safety, False),
    "homing": (parse_homing, False),
    "daemon": (parse_daemon, False),
    "plant": (_provided("plant"), False),   # the soft plant's (sim_plant.config)
    "trajectory": (parse_trajectory, False),   # preparation in blocks (arrowd.config.trajectory)
    "buses": (parse_buses, False),      # CAN buses (arrowd.config.bus); absent: no CANopen path
    "drives": (parse_drives, False),    # CiA 402 drives on those buses
    "live": (parse_live, False),        # the Foxglove live view (arrowd.config.live, arrowd.live)
    "tune": (parse_tune, False),        # what arrow-tune searches (arrowd.config.tune)
}

#: optional sections that take their defaults when absent
DEFAULTED = {"loop", "safety", "homing", "daemon", "plant", "trajectory", "live"}


@dataclass(frozen=True)
class Config:
    source: str
    robot: RobotConfig
    control: ControlConfig
    sections: dict = field(default_factory=dict)   #: every parsed section by name

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["sections"][name]
        except KeyError:
            raise AttributeError(name) from None


def _build(root: Section) -> Config:
    parsed: dict[str, Any] = {}
    for name, (parser, required) in SECTIONS.items():
        if root.has(name):
            parsed[name] = parser(root.section(name))
        elif required:
            raise root.error(None, f"missing required section {name!r}")
        elif name in DEFAULTED:
            parsed[name] = parser(root.section(name, None))
        else:
            parsed[name] = None
    for key in root.keys():
        if key not in SECTIONS:
            raise root.error(key, f"unknown section (expected one of {', '.join(SECTIONS)})")
    _resolve_block_length(root, parsed)
    parsed["control"] = check_across_sections(root, parsed)
    if parsed["tune"] is not None:
        check_tune_paths(root, parsed["tune"], _build)
    return Config(source=root.source, robot=parsed["robot"], control=parsed["control"],
                  sections=parsed)


def _resolve_block_length(root: Section, parsed: dict) -> None:
    """A trajectory block must hold the path of the longest controlled stop (the cycle stops on the
    blocks it has when the next one is late): at the fastest joint speed v the stop lasts
    T = 1.875 v / stop_decel and covers T / 2 of the path's time (``arrowd.loop.reference``).
    Without ``trajectory.block_s`` the block is that path rounded up to 0.1 s (0.5 s with the
    default limits: the ring's memory is its slots times the block); a given one shorter is refused."""
    tc, sc = parsed["trajectory"], parsed["safety"]
    path_s = 0.5 * max(1.875 * sc.max_joint_speed_m_s / sc.stop_decel_m_s2, 0.02)
    if tc.block_s is None:
        parsed["trajectory"] = dataclasses.replace(tc, block_s=math.ceil(round(path_s * 10.0, 9)) / 10.0)
    elif tc.block_s < path_s:
        sec = root.section("trajectory", None)
        raise sec.error("block_s", f"{tc.block_s:g} s is shorter than the path of the longest controlled "
                                   f"stop, {path_s:.3g} s (safety.max_joint_speed_m_s / stop_decel_m_s2)")


def load_config(path: str | Path) -> Config:
    """Load and validate a configuration file."""
    return _build(load_yaml(path))


def load_config_with(path: str | Path, overrides: dict) -> Config:
    """:func:`load_config` with each ``key path -> value`` of ``overrides`` set over the file's
    values (``arrow-tune``'s trials and plant variations, :func:`arrowd.config.tune.apply_overrides`;
    the ``tune`` section left out), checked as the file's own values are."""
    root = load_yaml(path)
    return _build(Section(apply_overrides(root._data, overrides), "", root.source))


def config_from_text(text: str, source: str = "<string>") -> Config:
    """Load and validate configuration text (tests, tools)."""
    return _build(parse_yaml(text, source))


def load_model(source) -> RobotModel:
    """The robot model of a configuration file's path, a :class:`Config` or a
    :class:`~arrowd.config.robot.RobotConfig` (:func:`arrowd.model.model_from_robot_config`)."""
    if isinstance(source, (str, Path)):
        source = load_config(source)
    if isinstance(source, Config):
        source = source.robot
    if not isinstance(source, RobotConfig):
        raise TypeError(f"load_model takes a path, a Config or a RobotConfig, got {type(source).__name__}")
    return model_from_robot_config(source)


__all__ = ["Config", "ConfigError", "load_config", "load_config_with", "config_from_text", "load_model", "Section"]
