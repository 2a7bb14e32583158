"""What other installed packages add to the daemon, found by name through entry points.

The daemon imports none of these packages: it looks them up here, so a cell's daemon on real drives
never loads the simulator, and the simulator is one provider among any others installed.

- ``arrowd.soft_plant``: the soft plant the cycle runs at the far end of its own buses, by the value
  of ``loop.soft_plant`` (``sim_plant`` provides ``in_process``).  The entry point names a function
  ``build(cfg, *, lockstep, buses, seed) -> (plant, requests)``: ``buses`` the plant's ends of the
  in-process bus pairs by bus name (empty: the plant opens its own), ``seed`` None or an override of
  the plant's seed.  ``plant`` has ``start()``, ``process_pending()`` (answer what is on the buses,
  without blocking), ``t`` (plant time, s) and ``close()``; ``requests`` maps the cycle requests the
  plant adds (its test hooks, e.g. ``inject``) to their handlers, which exist only with the plant.
- ``arrowd.config_section``: a configuration section that the package owning it parses, by the
  section's name (``sim_plant`` provides ``plant``).  The entry point names the parser,
  ``Section -> value``; its errors name file, line and key path as every section's do.
"""

from __future__ import annotations

import functools
from importlib import metadata
from typing import Any

from arrowd.errors import ConfigError

SOFT_PLANT = "arrowd.soft_plant"
CONFIG_SECTION = "arrowd.config_section"


@functools.cache
def _entry_points(group: str) -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=group)}


def provider(group: str, name: str) -> Any | None:
    """What the entry point ``name`` of ``group`` names, loaded (None: no package provides it)."""
    ep = _entry_points(group).get(name)
    return None if ep is None else ep.load()


def soft_plant_builder(cfg) -> Any:
    """The builder of ``cfg``'s ``loop.soft_plant``; a :class:`ConfigError` naming the key when no
    installed package provides it."""
    name = cfg.loop.soft_plant
    build = provider(SOFT_PLANT, name)
    if build is None:
        raise ConfigError(f"{cfg.source}: loop.soft_plant: {name}: no installed package provides "
                          f"this soft plant (entry point group {SOFT_PLANT!r}; sim_plant provides "
                          f"'in_process')")
    return build


def config_section_parser(name: str) -> Any | None:
    """The parser an installed package provides for section ``name`` (None: none does)."""
    return provider(CONFIG_SECTION, name)
