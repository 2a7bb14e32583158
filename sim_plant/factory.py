"""The soft plant as the daemon's plug-in: what ``pyproject.toml`` registers for :mod:`arrowd.plugins`.

- :func:`in_process` (entry point ``arrowd.soft_plant``: ``in_process``): the plant that
  ``loop.soft_plant: in_process`` runs in the cycle's own thread, at the far end of its buses, with
  the cycle request it adds, ``inject``: a fault as a ``plant.faults`` entry would inject it
  (:meth:`sim_plant.plant.SimPlant.add_fault`; ``at`` omitted: at the next SYNC).  A daemon on real
  drives has no such request.
- ``plant`` (entry point ``arrowd.config_section``): :func:`sim_plant.config.parse_plant`.
"""

from __future__ import annotations

from typing import Any, Callable

from arrowd.errors import StateRefused
from sim_plant.plant import SimPlant, plant_from_config


def in_process(cfg: Any, *, lockstep: bool, buses: dict, seed: int | None = None
               ) -> tuple[SimPlant, dict[str, Callable]]:
    """The soft plant of ``cfg`` on ``buses`` (its ends of the in-process pairs; the rest it opens)
    and its cycle requests."""
    plant = plant_from_config(cfg, lockstep=lockstep, buses=buses, seed=seed)
    return plant, {"inject": _inject_request(plant)}


def _inject_request(plant: SimPlant) -> Callable:
    def inject(kind: str, drive: int = 0, at: float | None = None, **extra) -> dict:
        """Inject a fault of ``kind`` on ``drive`` (1-based) at plant time ``at``, s (None: at the
        next SYNC); refused with the reason when the fault is not a valid ``plant.faults`` entry."""
        try:
            plant.add_fault(kind, drive, at, **extra)
        except ValueError as exc:                  # ConfigError too: a bad entry
            raise StateRefused(f"inject: {exc}") from None
        return {"kind": kind, "drive": drive}
    return inject
