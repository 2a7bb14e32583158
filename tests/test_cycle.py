"""The cycle in lockstep on the soft plant (simulated CiA 402 drives over a virtual CAN bus): states,
homing, holding, trajectories, and each safety fault, from a plant-side cause, with its reaction."""

import numpy as np
import pytest

from cyclehelp import (
    assert_no_further_motion,
    assume_homed,
    enable_and_hold,
    plant_cycle,
    reply,
    run_until,
)


def test_configured_then_disabled_with_brakes_holding():
    cyc, plant, hw = plant_cycle()
    assert cyc.state == "disabled"
    X0 = plant.X.copy()
    for _ in range(2000):
        cyc.step()
    X1 = plant.X.copy()
    for _ in range(2000):
        cyc.step()
    # braked: the brakes' compliance takes up the load (< 0.3 mm), then nothing moves
    assert np.max(np.abs(X1 - X0)) < 3e-4
    assert np.max(np.abs(plant.X - X1)) < 1e-7
    assert np.all(cyc.force == 0.0)


def test_motion_refused_before_homing():
    cyc, plant, hw = plant_cycle()
    rid = cyc.submit("enable")
    cyc.step()
    ok, result = reply(cyc, rid)[1:]
    assert not ok and "not homed" in result["message"]
    from arrowd.trajectory import Move, plan_moves
    tr = plan_moves(cyc.model, cyc.model.home_pose, [Move((0.01, 0, -0.3, 0), 0.2)], cyc.dt)
    rid = cyc.submit("run", trajectory=tr)
    cyc.step()
    ok, result = reply(cyc, rid)[1:]
    assert not ok and result["message"] == "not homed"


def test_homing_finds_the_true_offsets_and_moves_to_home():
    cyc, plant, hw = plant_cycle(seed=11)
    assert np.max(np.abs(plant.encoder_offsets_m)) > 1e-3    # the plant starts with unknown offsets
    cyc.submit("home")
    run_until(cyc, lambda c: c.state == "homing", 5)
    n = run_until(cyc, lambda c: c.state in ("ready", "fault"), 60000)
    assert cyc.state == "ready", cyc.fault
    res = plant.cfg.encoder_resolution_m
    # homed positions equal the plant's true ones within the encoder resolution
    np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=res)
    for _ in range(200):
        cyc.step()
    np.testing.assert_allclose(cyc.q, plant.q, atol=res + 1e-7)
    np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)
    assert n * cyc.dt < cyc.cfg.homing.timeout_s


def test_homing_fails_naming_the_axis_without_switch():
    cyc, plant, hw = plant_cycle("homing:\n  max_travel_m: 0.012\n")
    plant.home_switch_m[3] += 0.05        # switch 4 is out of reach
    cyc.submit("home")
    run_until(cyc, lambda c: c.state == "fault", 60000)
    assert cyc.fault.kind == "homing_failed" and cyc.fault.drive == 4
    assert "axis 4" in cyc.fault.message
    # the six carriages stop together and hold: no further motion
    for _ in range(2000):
        cyc.step()
    q = plant.q.copy()
    for _ in range(500):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < 2e-6


def test_holding_keeps_the_pose_under_gravity():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    held = cyc.pose.copy()                  # the pose it was left in (on its brakes)
    np.testing.assert_allclose(held, plant.X, atol=2e-5)
    for _ in range(5000):
        cyc.step()
    assert cyc.state == "ready"
    # the estimates start from zero at enable: gravity is taken over by the adaptation within tens of um
    np.testing.assert_allclose(plant.X[:3], held[:3], atol=5e-5)
    assert abs(plant.X[3] - held[3]) < 2e-4


def run_move(cyc, to=(0.1, 0.02, -0.28, 0.1), T=0.5):
    from arrowd.trajectory import Move, plan_moves

    tr = plan_moves(cyc.model, cyc.pose, [Move(to, T)], cyc.dt, rest_before_s=0.0, rest_after_s=0.05)
    rid = cyc.submit("run", trajectory=tr)
    cyc.step()
    assert reply(cyc, rid)[1], reply(cyc, rid)
    return tr


def test_trajectory_runs_and_a_second_is_refused_while_running():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    tr = run_move(cyc)
    assert cyc.state == "running"
    rid = cyc.submit("run", trajectory=tr)
    cyc.step()
    ok, result = reply(cyc, rid)[1:]
    assert not ok and "running" in result["message"]
    run_until(cyc, lambda c: c.state == "ready", len(tr) + 10)
    np.testing.assert_allclose(plant.X, [0.1, 0.02, -0.28, 0.1], atol=5e-5)


def test_first_sample_must_be_at_the_current_pose():
    from arrowd.trajectory import Move, plan_moves

    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    tr = plan_moves(cyc.model, np.array([0.05, 0, -0.3, 0]), [Move((0.1, 0, -0.3, 0), 0.3)], cyc.dt)
    rid = cyc.submit("run", trajectory=tr)
    cyc.step()
    ok, result = reply(cyc, rid)[1:]
    assert not ok and "sample 0" in result["message"] and "approach" in result["message"]


def test_stop_decelerates_to_rest_and_holds():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    start = cyc.pose.copy()
    run_move(cyc, to=(0.3, 0.0, -0.30, 0.0), T=0.8)
    for _ in range(int(0.4 / cyc.dt)):         # mid-move, at speed
        cyc.step()
    speed = np.max(np.abs(plant.qdot))
    assert speed > 0.2
    cyc.submit("stop")
    n = run_until(cyc, lambda c: c.state == "ready", 5000)
    assert n * cyc.dt < 0.5
    for _ in range(500):
        cyc.step()
    assert np.max(np.abs(plant.qdot)) < 1e-3
    assert plant.X[0] < 0.3 - 0.01            # it did not finish the move
    # it stopped on the planned (checked) path: the straight segment from start to target
    u = (np.array([0.3, 0.0, -0.30, 0.0]) - start) / np.linalg.norm(np.array([0.3, 0.0, -0.30, 0.0]) - start)
    d = cyc.reference.X_d - start
    assert np.linalg.norm(d - (d @ u) * u) < 1e-9 and 0 < d @ u
    np.testing.assert_allclose(plant.X[:3], cyc.reference.X_d[:3], atol=3e-5)
    assert abs(plant.X[3] - cyc.reference.X_d[3]) < 1e-4


def fault_scenario(cause, extra="", cycles=3000, moving=False):
    cyc, plant, hw = plant_cycle(extra)
    enable_and_hold(cyc, plant)
    if moving:
        run_move(cyc, to=(0.2, 0.0, -0.30, 0.0), T=0.6)
        for _ in range(500):
            cyc.step()
    cause(cyc, plant, hw)
    n = run_until(cyc, lambda c: c.state == "fault", cycles)
    return cyc, plant, hw, n


def test_a_slipped_encoder_at_rest_is_inconsistent_and_quick_stops():
    """Carriage 3's encoder slips by 4 mm: no pose of the robot explains the six readings (the
    redundancy residual, arrowd.safety), so the drive is named and the robot stops on its brakes
    instead of being steered by the bad reading."""
    def cause(cyc, plant, hw):
        plant.encoder_offsets_m[2] += 0.004    # carriage 3's encoder slips by 4 mm
    cyc, plant, hw, n = fault_scenario(cause)
    assert cyc.fault.kind == "encoder_inconsistent" and cyc.fault.drive == 3
    assert n <= 1 + cyc.cfg.safety.encoder_residual_cycles     # (it must last that many cycles)
    assert cyc.fault.values["encoder_error_m"] == pytest.approx(0.004, abs=2e-6)
    assert cyc.drive_request == "quick_stop"
    q = plant.q.copy()
    for _ in range(1000):
        cyc.step()
    assert np.max(np.abs(plant.q - q)) < 1e-4   # it was at rest: the brakes hold it there


def test_following_error_at_rest_holds_in_control():
    def cause(cyc, plant, hw):
        plant.add_payload(30.0)                   # a heavy part put on the resting platform
    cyc, plant, hw, n = fault_scenario(cause, "safety:\n  following_error_m: 0.0001\n")
    assert cyc.fault.kind == "following_error"
    assert cyc.drive_request == "enabled"       # controlled: the drives hold the robot
    assert "window" in cyc.fault.message


def test_following_error_during_motion_decelerates_along_the_path_and_holds():
    def cause(cyc, plant, hw):
        plant.add_payload(30.0)                   # picked up a heavy part while moving
    cyc, plant, hw, n = fault_scenario(cause, "safety:\n  following_error_m: 0.0001\n"
                                              "  following_error_per_speed_s: 0.0\n", moving=True)
    assert cyc.fault.kind == "following_error"
    assert cyc.drive_request == "enabled" and cyc.reference.mode == "stopping"
    speed = np.max(np.abs(plant.qdot))
    assert speed > 0.1                            # it was moving fast when the fault came
    run_until(cyc, lambda c: c.reference.mode == "hold", 3000)
    assert cyc.state == "fault"                   # latched, holding
    # Theta_hat is frozen in a fault, so the 30 kg the model does not know are taken up by L1's
    # estimates alone: the robot creeps back towards the held pose (about 5 um per 0.2 s, the
    # error falling) instead of settling within 0.2 s as the adapting feedforward let it
    err0 = np.max(np.abs(cyc.reference.q_d - plant.q))
    assert_no_further_motion(cyc, plant, settle=1000, tol=1.5e-5)
    assert np.max(np.abs(cyc.reference.q_d - plant.q)) < err0 < 2e-4


def test_joint_limit():
    def cause(cyc, plant, hw):
        plant.encoder_offsets_m[0] -= 1.0       # reads beyond the rail travel
    cyc, plant, hw, n = fault_scenario(cause)
    assert cyc.fault.kind == "joint_limit" and cyc.fault.drive == 1 and n <= 2


def test_sustained_saturation_from_a_heavy_payload():
    def cause(cyc, plant, hw):
        plant.add_payload(150.0)
    cyc, plant, hw, n = fault_scenario(cause, "safety:\n  saturation_time_s: 0.004\n"
                                              "  following_error_m: 0.05\n")
    assert cyc.fault.kind == "force_saturation"
    assert n >= int(0.004 / cyc.dt)


def test_missing_feedback():
    def cause(cyc, plant, hw):
        hw.plant.drives[4].on_nmt(bytes([0x02, 5]), hw.plant.t)     # drive 5 drops to STOPPED: no PDOs
    cyc, plant, hw, n = fault_scenario(cause, moving=True)
    assert cyc.fault.kind == "feedback_missing" and cyc.fault.drive == 5
    assert n == cyc.cfg.safety.feedback_missing_cycles
    assert cyc.drive_request == "quick_stop"     # feedback lost: CiA 402 quick stop
    assert_no_further_motion(cyc, plant)


def test_drive_fault_in_statusword():
    def cause(cyc, plant, hw):
        hw.plant.drives[1]._fault(0x5000, 0x01, emcy=False)   # drive 2 faults (hardware) without an EMCY
    cyc, plant, hw, n = fault_scenario(cause, moving=True)
    assert cyc.fault.kind == "drive_fault" and cyc.fault.drive == 2 and n <= 2
    assert cyc.drive_request == "quick_stop"
    assert_no_further_motion(cyc, plant)


def test_nan_in_the_cycle():
    def cause(cyc, plant, hw):
        # positions cross the bus as integer counts, so a NaN can only arise inside the cycle:
        # a numerical failure of the velocity estimate's state on axis 6 (the steady path's
        # kernel and the phases read the same state)
        cyc.velocity.v[5] = np.nan
    cyc, plant, hw, n = fault_scenario(cause)
    assert cyc.fault.kind == "non_finite" and n <= 2
    assert np.all(np.isfinite(cyc.force))


def test_too_many_overruns():
    cyc, plant, hw = plant_cycle("safety:\n  overrun_limit: 20\n  overrun_window_cycles: 100\n")
    enable_and_hold(cyc, plant)
    for _ in range(19):
        cyc.step(overran=True)
    assert cyc.state == "ready"
    cyc.step(overran=True)
    assert cyc.state == "fault" and cyc.fault.kind == "overruns"


def test_overruns_with_the_drives_disabled_are_counted_but_neither_a_fault_nor_held_against_motion():
    """Nothing moves while the drives are disabled: overruns there latch no fault (a stall of the
    host at a cell's start did) and do not fill the window the enabled drives are judged by;
    status counts every one."""
    cyc, plant, hw = plant_cycle("safety:\n  overrun_limit: 20\n  overrun_window_cycles: 100\n")
    assume_homed(cyc, plant)
    for _ in range(30):
        cyc.step(overran=3)
    assert cyc.state == "disabled" and cyc.fault is None and cyc.overruns == 30
    cyc.submit("enable")
    run_until(cyc, lambda c: c.state == "ready", 200)
    for _ in range(6):
        cyc.step(overran=3)
    assert cyc.state == "ready" and cyc.overruns == 36
    cyc.step(overran=3)
    assert cyc.state == "fault" and cyc.fault.kind == "overruns"
    assert "21 cycle overruns within the last 100 cycles" in cyc.fault.message


def test_fault_latches_until_reset_then_disabled():
    def cause(cyc, plant, hw):
        plant.encoder_offsets_m[2] += 0.004
    cyc, plant, hw, n = fault_scenario(cause)
    rid = cyc.submit("enable")
    cyc.step()
    assert not reply(cyc, rid)[1]
    cyc.submit("reset")
    run_until(cyc, lambda c: c.state == "disabled", 10)
    assert cyc.fault is None


def test_estop_from_running_quick_stops():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    run_move(cyc, to=(0.3, 0.0, -0.30, 0.0), T=0.8)
    for _ in range(1500):
        cyc.step()
    cyc.submit("estop")
    cyc.step()
    assert cyc.state == "estop"
    cyc.step()
    cyc.step()                 # the drives latch the RPDO at the next SYNC
    assert [d.controlword for d in hw.plant.drives] == [0x0002] * 6
    assert all(d.state.name == "QUICK_STOP_ACTIVE" for d in hw.plant.drives)
    assert_no_further_motion(cyc, plant)


def test_controller_switch_refused_while_running():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    rid = cyc.submit("set_controller", name="l1")
    cyc.step()
    assert reply(cyc, rid)[1] and cyc.controller_name == "l1"
    run_move(cyc)
    rid = cyc.submit("set_controller", name="pd")
    cyc.step()
    assert not reply(cyc, rid)[1] and cyc.controller_name == "l1"


@pytest.mark.parametrize("where", ["phases", "steady"])
def test_an_exception_in_the_cycle_is_a_fault_with_quick_stop(where):
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)

    def broken(*a, **k):
        raise ZeroDivisionError("controller blew up")
    if where == "phases":
        cyc.take_steady_path = False
        cyc.controllers[cyc.controller_name].step = broken
    else:
        cyc.steady.control = broken
    cyc.step()
    assert cyc.state == "fault" and cyc.fault.kind == "cycle_exception"
    assert "ZeroDivisionError: controller blew up" in cyc.fault.message
    assert np.all(cyc.force == 0.0)
    cyc.step()
    cyc.step()                 # the drives latch the RPDO at the next SYNC
    assert [d.controlword for d in hw.plant.drives] == [0x0002] * 6   # quick stop to every drive
    assert_no_further_motion(cyc, plant)


def test_after_an_overrun_the_reference_follows_the_clock():
    """A cycle that starts 1 + m periods after the last (the pacer skipped m deadlines) takes the
    trajectory's sample of that time, not the next one: the robot did not wait for the cycle."""
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    run_move(cyc, to=(0.05, 0.0, -0.30, 0.0), T=0.5)
    for _ in range(100):
        cyc.step()
    k = cyc.reference.k
    cyc.step(overran=3)
    assert cyc.reference.k == k + 4
    np.testing.assert_array_equal(cyc.reference.q_d, cyc.reference.traj.q[k + 3])
    cyc.step()
    assert cyc.reference.k == k + 5


def test_velocity_estimate_divides_by_the_time_that_passed():
    from arrowd.control.filters import VelocityEstimator

    from oracles.filters import VelocityOracle

    for a in (VelocityOracle(2e-4, 6, None), VelocityEstimator(2e-4, 6, None)):
        q = np.zeros(6)
        a.update(q)
        v = a.update(q + 0.3e-4 * np.arange(6), periods=3)      # 3 periods of 0.05 m/s per joint index
        np.testing.assert_allclose(v, 0.05 * np.arange(6), rtol=1e-12)


def test_a_missing_tpdo_is_bridged_along_the_reference_not_read_as_a_stop():
    """In motion, a drive whose TPDO does not come keeps moving in the cycle's eyes (its last
    position moved along the reference: q + dt qdot_d + dt^2/2 qddot_d, the tracking error held)
    instead of standing still for a cycle and then jumping; when it is back the velocity estimate
    goes on without a step."""
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    run_move(cyc, to=(0.3, 0.0, -0.30, 0.0), T=0.8)
    for _ in range(int(0.4 / cyc.dt)):          # mid-move, at speed
        cyc.step()
    q, qdot = cyc.q.copy(), cyc.qdot.copy()
    v_d, a_d = cyc.reference.qdot_d.copy(), cyc.reference.qddot_d.copy()
    assert abs(qdot[2]) > 0.2
    hw.plant.drives[2].drop_tpdos(count=1)                                  # its TPDOs lost
    cyc.step()
    assert not cyc.fb.fresh[2] and cyc.missed_feedback >= 1 and cyc.bridging
    dt = cyc.dt
    assert cyc.q[2] == pytest.approx(q[2] + dt * (v_d[2] + 0.5 * dt * a_d[2]), abs=1e-12)
    assert cyc.qdot[2] == pytest.approx(qdot[2], rel=0.01)
    cyc.step()
    assert cyc.fb.fresh[2] and not cyc.bridging, cyc.fb.fresh
    assert abs(cyc.qdot[2] - qdot[2]) < 0.01 * abs(qdot[2]), (cyc.qdot[2], qdot[2])


def test_a_6_ms_feedback_gap_mid_move_is_bridged_within_5_um_and_ends_without_a_velocity_step():
    """Every drive's TPDOs lost for 32 cycles (6.4 ms; ``safety.feedback_missing_cycles`` raised
    to let it last) at speed, the reference trajectory's curvature meanwhile: the bridged q stays
    within 5 um of where the robot is, and the velocity estimate after the gap within 5 mm/s of the
    reference's (extrapolating the velocity estimate: 77 um and 0.28 m/s, measured)."""
    cyc, plant, hw = plant_cycle("safety:\n  feedback_missing_cycles: 100\n")
    enable_and_hold(cyc, plant)
    run_move(cyc, to=(0.3, 0.0, -0.30, 0.0), T=0.8)
    for _ in range(int(0.3 / cyc.dt)):
        cyc.step()
    sim = hw.plant
    for i in range(1, 7):
        sim.add_fault("tpdo_drop", drive=i, count=32)
    off_q, off_v = 0.0, 0.0
    for k in range(32 + 200):
        true_q = plant.measured_positions() + cyc.offsets     # what this cycle's TPDOs report
        cyc.step()
        off_q = max(off_q, float(np.max(np.abs(cyc.q - true_q))))
        if k >= 32:
            off_v = max(off_v, float(np.max(np.abs(cyc.qdot - cyc.reference.qdot_d))))
    assert cyc.state == "running" and cyc.missed_feedback >= 6 * 32
    assert off_q < 5e-6, off_q
    assert off_v < 5e-3, off_v


def test_homing_again_from_ready_does_not_slam_the_drives():
    """The offsets are zeroed when homing starts; the q of that cycle was built with them and must
    not reach the homing controller as a 30 mm error (it did: +-600 N, a following error)."""
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    assert np.max(np.abs(cyc.offsets)) > 1e-3            # the plant's random encoder offsets
    cyc.submit("home")
    peak = 0.0
    for _ in range(200):
        cyc.step()
        peak = max(peak, float(np.max(np.abs(cyc.force))))
    assert cyc.state == "homing" and cyc.fault is None
    assert peak < 200.0, peak                            # holding the robot: ~100 N, not 600 N


def test_an_in_process_plant_paced_by_the_clock_is_on_the_pair_bus_and_answers_every_sync():
    """``loop.pacing: realtime`` with the soft plant in process on ``virtual`` buses: both ends on
    the in-process pair (python-can's ``virtual`` copies every message: that cycle overran every
    period), the plant stepping on the wall clock, and each SYNC's TPDOs in at the next read."""
    import time

    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model
    from drivers.pairbus import PairBus

    from cyclehelp import sim_config

    cfg = sim_config("loop: {pacing: realtime}\n")
    hw = CanopenHardware.from_config(cfg, load_model(cfg))
    try:
        assert not hw.plant.lockstep
        assert all(isinstance(p.bus, PairBus) for p in hw.master._ports + hw.plant.ports)
        hw.open()
        fresh = []
        for _ in range(50):
            time.sleep(0.0002)
            hw.begin_cycle()
            fresh.append(hw.read(0.01).all_fresh)
            hw.write(np.zeros(hw.n))
        assert all(fresh[2:]), fresh
        assert hw.plant.syncs >= 50 and hw.plant.dynamics.t > 0.0
    finally:
        hw.close()
