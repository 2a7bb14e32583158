"""Helpers for in-process cycle tests: a Cycle on the software plant, lockstep."""

from __future__ import annotations

import numpy as np

from arrowd.hardware import PlantHardware
from arrowd.loop.cycle import Cycle
from arrowd.model import load_model
from sim_plant.dynamics import RobotPlant

from conftest import ROOT


def sim_config(extra: str = "", base: str = "sim.yaml"):
    """config/sim.yaml with ``extra`` YAML merged over it (a temporary file that includes it)."""
    import tempfile

    from arrowd.config import load_config

    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(f"include: {ROOT / 'config' / base}\n{extra}\n")
    return load_config(f.name)


def plant_cycle(extra: str = "", seed: int = 7):
    """(cycle, plant, hardware) with ideal drives stepping the plant directly."""
    cfg = sim_config(extra)
    model = load_model(cfg)
    plant = RobotPlant(model, cfg.plant, cfg.loop.period_s, seed=seed)
    hw = PlantHardware(plant)
    cyc = Cycle(cfg, model, hw)
    cyc.open()
    for _ in range(3):
        cyc.step()
    return cyc, plant, hw


def run_until(cyc, pred, max_cycles: int) -> int:
    for k in range(max_cycles):
        cyc.step()
        if pred(cyc):
            return k + 1
    raise AssertionError(f"condition not met in {max_cycles} cycles (state {cyc.state}, "
                         f"fault {cyc.fault and cyc.fault.message})")


def assume_homed(cyc, plant) -> None:
    """Skip the homing sequence (tested on its own): take the plant's true offsets."""
    cyc.offsets[:] = -plant.encoder_offsets_m
    cyc.homed = True
    cyc.safety.check_limits = True


def enable_and_hold(cyc, plant):
    assume_homed(cyc, plant)
    rid = cyc.submit("enable")
    run_until(cyc, lambda c: c.state == "ready", 200)
    return rid


def reply(cyc, rid):
    for r in cyc.replies:
        if r[0] == rid:
            return r
    raise AssertionError(f"no reply to request {rid}")


def assert_no_further_motion(cyc, plant, settle=3000, window=1000, tol=5e-6):
    """After ``settle`` cycles, the carriages move less than ``tol`` over ``window`` cycles."""
    for _ in range(settle):
        cyc.step()
    q = plant.q.copy()
    for _ in range(window):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < tol
