"""Homing from any start, over CAN on the simulated drives (lockstep): every home switch on at
power-up, some on and some off, 0.3 m from the switches either way (beyond ``homing.max_travel_m``:
the clear and the search approach at ``approach_speed_m_s`` within ``range_m``), and a switch that
never comes (a fault naming its axis).  The starts home at the default speeds (the offsets must come
out within one count: the latch pass at 0.4 mm/s moves 0.08 um a cycle); the dead switch, a
question of the sequence's logic, on the quicker homing (``cyclehelp.QUICK_HOMING``)."""

import numpy as np
import pytest

from cyclehelp import QUICK_HOMING, plant_cycle, run_until

#: cycles for a whole homing sequence (the sequence's own timeout is 60 s = 300000 cycles)
HOMING_CYCLES = 150000


def _switches(cyc, plant):
    return plant.q > plant.home_switch_m


@pytest.mark.parametrize("pose, on", [
    ([0.02, 0.0, -0.30, 0.0], [1, 2, 3, 4, 5, 6]),          # 15 mm along +x: every switch on
    ([0.00515, 0.0, -0.30, 0.0], [1, 3, 4, 5]),             # 0.05-0.45 mm past four, short of two
    ([0.30, 0.0, -0.30, 0.0], [1, 2, 3, 4, 5, 6]),          # 0.3 m along +x (a fault mid-run, a restart)
    ([-0.30, 0.0, -0.30, 0.0], []),                          # 0.3 m along -x: every switch far off
], ids=["all_on", "some_on", "far_along_plus_x", "far_along_minus_x"])
def test_homing_from_a_start_with_switches_on_ends_at_x0_with_the_true_offsets(pose, on):
    cyc, plant, hw = plant_cycle(f"plant:\n  initial_pose: {pose}\n")
    assert (np.flatnonzero(_switches(cyc, plant)) + 1).tolist() == on      # the start is what it says
    cyc.submit("home")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), HOMING_CYCLES)
    assert cyc.state == "ready", cyc.fault
    assert cyc.homed
    res = cyc.cfg.plant.encoder_resolution_m
    np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=res)
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)


def test_a_home_switch_that_never_comes_is_a_homing_fault_naming_its_axis():
    # drive 4's switch is dead from power-on; the others are found
    cyc, plant, hw = plant_cycle(QUICK_HOMING + "plant:\n  faults:\n    - {at: 0, drive: 4, kind: home_switch_dead}\n")
    q0 = plant.q.copy()
    cyc.submit("home")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), HOMING_CYCLES)
    assert cyc.state == "fault"
    assert cyc.fault.kind == "homing_failed" and cyc.fault.drive == 4, cyc.fault
    assert "axis 4" in cyc.fault.message and "no home switch" in cyc.fault.message
    assert not cyc.homed
    # the search went homing.max_travel_m past the first switch that rose (the approach, fast until
    # then, slowed to the search speed there), no further than its stop
    switch = np.asarray(cyc.cfg.robot.home_switch_m)
    assert not np.any(q0 > switch)                   # a start below every switch: no clear phase
    first = float(np.min(np.delete(switch - q0, 3)))
    travel = float(np.max(plant.q - q0)) - first
    assert cyc.cfg.homing.max_travel_m <= travel <= cyc.cfg.homing.max_travel_m + 0.002, travel
    q = plant.q.copy()
    for _ in range(3000):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < 1e-3        # stopped: only the deceleration after the fault
    cyc.submit("reset")
    run_until(cyc, lambda c: c.state == "disabled", 2000)
