"""Homing from any start, over CAN on the simulated drives (lockstep): every home switch on at
power-up, some on and some off, 0.3 m from the switches either way (the clear and the search at
``approach_speed_m_s``), corners of the workspace at theta +-20 deg, a homed robot from the issue's
pose and from rest after an e-stop mid-trajectory (to X0 on its offsets first), and a switch that
never comes (a fault naming its axis).  The starts near X0 home at the default speeds (the offsets
must come out within one count: the latch pass at 0.4 mm/s moves 0.08 um a cycle); the rest, a
question of the sequence's logic, on quicker homings (``cyclehelp.QUICK_HOMING``)."""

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
    # the search went past where drive 4's switch is (it is dead), and no further than the window
    # the other five edges leave it for any pose of the workspace (arrowd.homing_geometry), with
    # the platform inside the workspace
    switch = np.asarray(cyc.cfg.robot.home_switch_m)
    assert not np.any(q0 > switch)                   # a start below every switch: no clear phase
    first = float(np.min(np.delete(switch - q0, 3)))
    travel = float(np.max(plant.q - q0)) - first
    g = cyc.reference.homing.geometry
    assert switch[3] - q0[3] - first < travel < g.edge_hi[3] - g.edge_lo[3], travel
    assert plant.X[0] <= cyc.cfg.robot.workspace.x_m[1]
    q = plant.q.copy()
    for _ in range(3000):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < 1e-3        # stopped: only the deceleration after the fault
    cyc.submit("reset")
    run_until(cyc, lambda c: c.state == "disabled", 2000)


#: QUICK_HOMING with a quicker approach (0.2 m/s, 2 m/s^2): the clear and the search over the
#: workspace in fewer cycles; the latch pass (2 mm/s) moves 0.4 um a cycle
QUICK_FAR = QUICK_HOMING + "  approach_speed_m_s: 0.2\n  accel_m_s2: 2.0\n"


#: the moves of these tests without the planner's rests before and after
RESTS = {"rest_before_s": 0.0, "rest_after_s": 0.05}


def _home_and_check(cyc, plant, max_cycles=200000):
    cyc.submit("home")
    run_until(cyc, lambda c: c.state == "homing", 5)
    run_until(cyc, lambda c: c.state in ("ready", "fault"), max_cycles)
    assert cyc.state == "ready" and cyc.homed, cyc.fault
    np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=4 * cyc.cfg.plant.encoder_resolution_m)
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)


def test_homed_from_the_issues_pose_and_after_an_estop_mid_trajectory_homing_again_ends_at_x0():
    """The issue's reproduction: homed, moved to (0.35, 0.05, -0.25 m, 12 deg), homed again (it
    failed: axis 1's switch still on 30 mm past the first edge).  A homed robot moves to X0 on its
    offsets first, then searches there.  And from rest after an e-stop mid-trajectory: reset, home."""
    from arrowd.trajectory import Move, plan_moves

    from cyclehelp import enable_and_hold

    cyc, plant, hw = plant_cycle(QUICK_HOMING + "  pre_search_speed_m_s: 0.3\n")
    enable_and_hold(cyc, plant)                          # homed (on the plant's true offsets), at X0
    X = (0.35, 0.05, -0.25, np.radians(12.0))
    cyc.submit("run", trajectory=plan_moves(cyc.model, cyc.pose.copy(), [Move(X, 1.0)], cyc.dt, **RESTS))
    run_until(cyc, lambda c: c.state == "running", 5)
    run_until(cyc, lambda c: c.state == "ready", 9000)
    np.testing.assert_allclose(plant.X, X, atol=1e-4)
    assert np.all(plant.q > plant.home_switch_m)          # every switch on, as in the issue
    cyc.submit("home")
    run_until(cyc, lambda c: c.reference.mode == "homing", 20000)     # at X0: the search begins
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=1e-4)
    assert not cyc.homed and not np.any(plant.q > plant.home_switch_m)
    peak = 0.0                      # the offsets forgotten there reach no controller as an error
    for _ in range(200):
        cyc.step()
        peak = max(peak, float(np.max(np.abs(cyc.force))))
    assert peak < 200.0, peak       # holding the robot: ~100 N, not 600 N
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 40000)
    assert cyc.state == "ready", cyc.fault
    np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=4 * cyc.cfg.plant.encoder_resolution_m)
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)
    # an e-stop mid-way to a corner (theta -18 deg), the reset, and homing from where it stopped
    corner = (-0.35, -0.06, -0.38, np.radians(-18.0))
    cyc.submit("run", trajectory=plan_moves(cyc.model, cyc.pose.copy(), [Move(corner, 1.0)], cyc.dt, **RESTS))
    run_until(cyc, lambda c: c.state == "running", 5)
    for _ in range(2500):                                 # 0.5 s of 1 s: mid-way
        cyc.step()
    cyc.submit("estop")
    run_until(cyc, lambda c: c.state == "estop", 5)
    for _ in range(1000):                                 # 0.2 s: the quick stop's ramp and after
        cyc.step()
    stopped = plant.X.copy()
    assert np.max(np.abs(stopped - cyc.model.home_pose)) > 0.1
    cyc.submit("reset")
    run_until(cyc, lambda c: c.state == "disabled", 2000)
    _home_and_check(cyc, plant)


def test_unhomed_from_a_corner_of_the_workspace_homing_ends_at_x0_with_the_true_offsets():
    """Power-up with the platform at a corner (theta at +20 deg, every switch on: the clear's longest
    way, then the search): the switch edges lie up to 0.22 m apart in x; the search finds them with
    the platform inside the workspace.  The other corners: tests/test_homing_sequence.py."""
    pose = [0.40, 0.08, -0.22, 0.349066]
    cyc, plant, hw = plant_cycle(QUICK_FAR + f"plant:\n  initial_pose: {pose}\n")
    x_seen = [float(plant.X[0])]
    cyc.submit("home")
    run_until(cyc, lambda c: c.state == "homing", 5)

    def done(c):
        x_seen.append(float(plant.X[0]))
        return c.state in ("ready", "fault")

    run_until(cyc, done, 200000)
    assert cyc.state == "ready", cyc.fault
    np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=4 * cyc.cfg.plant.encoder_resolution_m)
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)
    lo, hi = cyc.cfg.robot.workspace.x_m
    assert lo - 1e-4 <= min(x_seen) and max(x_seen) <= hi + 1e-4, (min(x_seen), max(x_seen))


def test_a_stop_during_the_move_to_x0_before_the_search_ends_homing_there_still_homed():
    from cyclehelp import enable_and_hold

    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)                          # homed on the plant's true offsets
    offsets = cyc.offsets.copy()
    cyc.submit("home")
    run_until(cyc, lambda c: c.state == "homing", 5)
    assert cyc.homed and cyc.reference.mode == "trajectory"     # the move to X0 first, homed
    for _ in range(200):
        cyc.step()
    cyc.submit("stop")
    run_until(cyc, lambda c: c.state == "ready", 2000)
    assert cyc.homed and cyc.reference.mode == "hold" and cyc.fault is None
    np.testing.assert_array_equal(cyc.offsets, offsets)         # no search began
    for _ in range(500):
        cyc.step()
    assert cyc.state == "ready" and not cyc.search_after_move
