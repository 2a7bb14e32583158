"""Configuration: YAML files loaded into validated, frozen dataclasses.

``load_config(path)`` reads every section the file has; a wrong type, a missing or unknown key, an
array of the wrong shape or a value out of range raises :class:`arrowd.errors.ConfigError` naming the
file, the line, the key path and what was expected.  Each section has its own parser module; add a
section by adding it to ``SECTIONS``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from arrowd.config.bus import parse_buses, parse_drives
from arrowd.config.control import ControlConfig, parse_control
from arrowd.config.daemon import parse_daemon, parse_homing, parse_loop, parse_safety
from arrowd.config.plant import parse_plant
from arrowd.config.reader import Section, load_yaml, parse_yaml
from arrowd.config.robot import RobotConfig, parse_robot
from arrowd.errors import ConfigError

#: section name -> (parser, required)
SECTIONS: dict[str, tuple[Callable[[Section], Any], bool]] = {
    "robot": (parse_robot, True),
    "control": (parse_control, True),
    "loop": (parse_loop, False),
    "safety": (parse_safety, False),
    "homing": (parse_homing, False),
    "daemon": (parse_daemon, False),
    "plant": (parse_plant, False),
    "buses": (parse_buses, False),      # CAN buses (arrowd.config.bus); absent: no CANopen path
    "drives": (parse_drives, False),    # CiA 402 drives on those buses
}

#: optional sections that take their defaults when absent
DEFAULTED = {"loop", "safety", "homing", "daemon", "plant"}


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
    from arrowd.config.checks import check_across_sections

    parsed["control"] = check_across_sections(root, parsed)
    return Config(source=root.source, robot=parsed["robot"], control=parsed["control"],
                  sections=parsed)


def load_config(path: str | Path) -> Config:
    """Load and validate a configuration file."""
    return _build(load_yaml(path))


def config_from_text(text: str, source: str = "<string>") -> Config:
    """Load and validate configuration text (tests, tools)."""
    return _build(parse_yaml(text, source))


__all__ = ["Config", "ConfigError", "load_config", "config_from_text", "Section"]
