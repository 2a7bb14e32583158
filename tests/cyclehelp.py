"""Helpers for in-process cycle tests: the daemon's Cycle on the soft plant (six simulated CiA 402
drives and the robot, every frame over a virtual CAN bus through the driver), lockstep."""

from __future__ import annotations

import numpy as np

from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_model
from arrowd.loop.cycle import Cycle

from conftest import ROOT


def sim_config(extra: str = "", base: str = "sim.yaml"):
    """config/sim.yaml with ``extra`` YAML merged over it (a temporary file that includes it)."""
    import tempfile

    from arrowd.config import load_config

    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(f"include: {ROOT / 'config' / base}\n{extra}\n")
    return load_config(f.name)


#: a homing three to four times quicker than the defaults (search 20 mm/s, latch 2 mm/s, the move to
#: X0 in 0.3 s): the same sequence in fewer cycles, for tests about homing's logic rather than its speeds
QUICK_HOMING = "homing:\n  search_speed_m_s: 0.02\n  latch_speed_m_s: 0.002\n  home_move_s: 0.3\n"

def plant_cycle(extra: str = "", seed: int = 7):
    """(cycle, plant dynamics, hardware): the cycle over CAN, opened, drives configured, disabled."""
    cfg = sim_config(extra)
    model = load_model(cfg)
    hw = CanopenHardware.from_config(cfg, model, seed=seed)
    cyc = Cycle(cfg, model, hw)
    OPEN.append(cyc)
    cyc.open()
    run_until(cyc, lambda c: c.state == "disabled", 10)
    return cyc, hw.plant.dynamics, hw


#: cycles opened by plant_cycle; conftest closes them after each test, so no bus of an earlier
#: test stays on the shared virtual channel
OPEN: list = []


def close_all() -> None:
    while OPEN:
        OPEN.pop().shutdown()


def telemetry_cycle(cfg, capacity: int):
    """The cycle of ``cfg`` over CAN on the soft plant (seed 7), opened, writing a telemetry ring of
    the config's layout (its drives' extra objects included): (cycle, hardware, ring, layout).  The
    caller shuts the cycle down and closes the ring."""
    from arrowd.telemetry import TelemetryLayout, TelemetryRing, drive_object_groups

    model = load_model(cfg)
    layout = TelemetryLayout(model.n_joints, drive_object_groups(cfg))
    ring = TelemetryRing.create(layout, capacity=capacity)
    hw = CanopenHardware.from_config(cfg, model, seed=7)
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    cyc.open()
    return cyc, hw, ring, layout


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
    """(id, ok, result) of the reply to request ``rid``."""
    for r in cyc.replies:
        if r.id == rid:
            return r.id, r.ok, r.result
    raise AssertionError(f"no reply to request {rid}")


def assert_no_further_motion(cyc, plant, settle=3000, window=1000, tol=5e-6):
    """After ``settle`` cycles, the carriages move less than ``tol`` over ``window`` cycles."""
    for _ in range(settle):
        cyc.step()
    q = plant.q.copy()
    for _ in range(window):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < tol
