"""SafetyMonitor on its own: each limit at its boundary, the kernel's checks and their numpy oracle's."""

import numpy as np
import pytest

from arrowd.config.daemon import SafetyConfig
from arrowd.safety import SafetyMonitor

from oracles.safety import SafetyOracle

N = 6
Q = np.array([-0.77, 0.77, -0.5, -0.5, -0.77, 0.77])
NOSAT = np.zeros(N, dtype=bool)


#: the kernel's checks and the numpy oracle's
IMPLS = {"oracle": SafetyOracle, "kernel": SafetyMonitor}


@pytest.fixture(params=list(IMPLS))
def monitor(request):
    return lambda **kw: make_monitor(request.param, **kw)


def make_monitor(impl, **kw):
    base = dict(following_error_m=0.002, following_error_per_speed_s=0.005, saturation_time_s=0.001,
                feedback_missing_cycles=3, overrun_limit=3, overrun_window_cycles=10,
                max_joint_speed_m_s=2.0, max_joint_accel_m_s2=40.0, stop_decel_m_s2=4.0,
                start_tolerance_m=0.001)
    base.update(kw)
    return IMPLS[impl](SafetyConfig(**base), N, 2e-4, -1.35, 1.35)


def test_following_error_window_grows_with_speed(monitor):
    s = monitor()
    qd = Q.copy()
    qd[2] += 0.0039                                   # 3.9 mm behind
    slow, fast = np.zeros(N), np.full(N, 0.4)         # window 2 mm at rest, 4 mm at 0.4 m/s
    f = s.check(Q, qd, slow, np.zeros(N), NOSAT, True)
    assert f.kind == "following_error" and f.drive == 3
    assert f.values["window_m"] == pytest.approx(0.002) and f.values["error_m"] == pytest.approx(0.0039)
    assert s.check(Q, qd, fast, np.zeros(N), NOSAT, True) is None
    assert s.check(Q, qd, slow, np.zeros(N), NOSAT, False) is None      # drives off: no window


def test_saturation_must_last_in_a_row(monitor):
    s = monitor()                                     # 1 ms = 5 cycles
    sat = NOSAT.copy()
    sat[4] = True
    for _ in range(4):
        assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True) is None
    assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), NOSAT, True) is None   # a gap resets it
    for _ in range(4):
        assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True) is None
    f = s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True)
    assert f.kind == "force_saturation" and f.drive == 5


def test_joint_limits_only_once_homed_and_nan(monitor):
    s = monitor()
    q = Q.copy()
    q[1] = 1.4
    assert s.check(q, q, np.zeros(N), np.zeros(N), NOSAT, False).kind == "joint_limit"
    s.check_limits = False
    assert s.check(q, q, np.zeros(N), np.zeros(N), NOSAT, False) is None
    f = np.zeros(N)
    f[3] = np.inf
    fault = s.check(Q, Q, np.zeros(N), f, NOSAT, True)
    assert fault.kind == "non_finite" and fault.drive == 4


def test_missing_feedback_in_a_row_and_overruns_in_a_window(monitor):
    s = monitor()
    fresh = np.ones(N, dtype=bool)
    fresh[0] = False
    assert s.count_feedback(fresh) is None and s.count_feedback(fresh) is None
    assert s.count_feedback(np.ones(N, dtype=bool)) is None                   # arrived: reset
    assert s.count_feedback(fresh) is None and s.count_feedback(fresh) is None
    assert s.count_feedback(fresh).drive == 1
    for k in range(20):                               # 2 overruns per 10 cycles: under the limit
        assert s.count_overrun(k % 5 == 0) is None
    s.reset()
    assert s.count_overrun(True) is None and s.count_overrun(True) is None
    assert s.count_overrun(True).kind == "overruns"
    s.reset()                                         # the drives disabled: not held against motion
    assert all(s.count_overrun(2, motion=False) is None for _ in range(5))
    assert s.count_overrun(2) is None
    assert s.count_overrun(1).message.startswith("3 cycle overruns")


# ------------------------------------------------------------------ encoder consistency
@pytest.fixture(scope="module")
def tracked():
    """The reference trajectory (config/arrow.yaml) tracked by extended L1 on the plant, as
    bench/paper_table.py runs it: (config, trajectory, measured q, commanded force, saturation)."""
    from arrowd.config import load_config, load_model
    from arrowd.control import VelocityEstimator, make_controller
    from arrowd.trajectory import plan_moves, reference_trajectory
    from sim_plant.dynamics import RobotPlant

    from conftest import CONFIG

    cfg = load_config(CONFIG)
    model = load_model(cfg)
    dt = cfg.loop.period_s
    start, moves, rests = reference_trajectory()
    tr = plan_moves(model, start, moves, dt, **rests)
    plant = RobotPlant(model, cfg.plant, dt, X0=tr.X[0])
    ctrl = make_controller("extended_l1", cfg.control, dt, N)
    vel = VelocityEstimator(dt, N, cfg.control.velocity_cutoff_hz)
    offsets = plant.encoder_offsets_m              # what homing finds
    q0 = plant.measured_positions() - offsets
    ctrl.reset(q0)
    vel.reset(q0)
    Qm, F, SAT = np.empty((len(tr), N)), np.empty((len(tr), N)), np.empty((len(tr), N), dtype=bool)
    pending = np.zeros(N)
    for k in range(len(tr)):
        Qm[k] = qm = plant.measured_positions() - offsets
        out = ctrl.step(qm, vel.update(qm), tr.q[k], tr.qdot[k], tr.qddot[k], tr.Y[k], tr.R[k])
        plant.step(pending)                        # one cycle of transport delay (CONVENTIONS)
        pending[:] = out.force_n
        F[k], SAT[k] = out.force_n, out.saturated
    return cfg, tr, Qm, F, SAT


def _arrow_monitor(cfg, impl):
    lo, hi = cfg.robot.rail_travel_m
    return IMPLS[impl](cfg.safety, N, cfg.loop.period_s, lo, hi)


@pytest.mark.parametrize("impl", IMPLS)
def test_the_reference_trajectory_tracked_by_extended_l1_never_fires(tracked, impl):
    """48 001 cycles, every check on: no fault.  The largest normalized residual is about 0.1 um
    (the encoder's resolution), 500 times below the window."""
    cfg, tr, Qm, F, SAT = tracked
    s = _arrow_monitor(cfg, impl)
    worst = 0.0
    for k in range(len(tr)):
        assert s.check(Qm[k], tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k]) is None, k
        if k % 50 == 0:
            worst = max(worst, float(np.max(SafetyMonitor._residuals(Qm[k], tr.q[k], tr.R[k])[0])))
    print(f"\nlargest normalized residual on the reference run: {worst * 1e6:.3f} um "
          f"(window {cfg.safety.encoder_residual_m * 1e6:.0f} um)")
    assert 0.0 < worst < cfg.safety.encoder_residual_m / 100


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("drive", range(1, N + 1))
def test_a_frozen_encoder_on_the_reference_trajectory_is_named(tracked, impl, drive):
    """Drive ``drive``'s reading frozen at its fastest sample and where it passes 0.1 m/s: the
    fault names it (drives 1 and 3, 4 and 5 look alike to the residual alone) within
    window / (sqrt((I - R)_jj) |qdot_d| dt) + 1 cycles, and the ``encoder_residual_cycles`` - 1
    cycles it must stay over the window, with the reading's error measured."""
    cfg, tr, Qm, F, SAT = tracked
    j = drive - 1
    v = np.abs(tr.qdot[:, j])
    for kf in (int(np.argmax(v)), int(np.argmax(v > 0.1))):
        s = _arrow_monitor(cfg, impl)
        S_jj = 1.0 - tr.R[kf][j, j]
        bound = (int(np.ceil(cfg.safety.encoder_residual_m / (np.sqrt(S_jj) * v[kf] * cfg.loop.period_s)))
                 + cfg.safety.encoder_residual_cycles)
        for n in range(1, bound + 1):
            k = kf + n
            q = Qm[k].copy()
            q[j] = Qm[kf, j]
            f = s.check(q, tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k])
            if f is not None:
                break
        assert f is not None, f"drive {drive} frozen at sample {kf} ({v[kf]:.3f} m/s): no fault in {bound} cycles"
        assert (f.kind, f.drive) == ("encoder_inconsistent", drive), f
        assert f.reaction.value == "quick_stop"
        true_error = Qm[kf, j] - Qm[k, j]
        assert f.values["encoder_error_m"] == pytest.approx(true_error, abs=2e-6)
        assert f.values["residual_m"] > cfg.safety.encoder_residual_m


@pytest.mark.parametrize("impl", IMPLS)
def test_a_reading_one_period_late_is_no_fault_a_reading_that_stays_wrong_is(tracked, impl):
    """A TPDO that answered the previous SYNC taken as this one's (the real-time cell, a plant
    late by a period: a PDO carries no SYNC counter) is over the window for that cycle only, and
    no fault; ``encoder_residual_cycles`` cycles in a row over it are one, naming the drive."""
    cfg, tr, Qm, F, SAT = tracked
    j = 0
    v = np.abs(tr.qdot[:, j])
    kf = int(np.argmax(v))
    s = _arrow_monitor(cfg, impl)
    late = [Qm[k].copy() for k in range(kf - 5, kf + 6)]
    late[5][j] = Qm[kf - 1, j]                     # this cycle reads the last cycle's position
    z = SafetyMonitor._residuals(late[5], tr.q[kf], tr.R[kf])[0]
    assert z.max() > cfg.safety.encoder_residual_m   # over the window, that one cycle
    for n, k in enumerate(range(kf - 5, kf + 6)):
        assert s.check(late[n], tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k]) is None, k
    s = _arrow_monitor(cfg, impl)
    faults = []
    for n, k in enumerate(range(kf, kf + 5)):
        q = Qm[k].copy()
        q[j] = Qm[k - 1, j] if n < 3 else Qm[k, j]    # three cycles in a row a period late
        faults.append(s.check(q, tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k]))
    assert faults[:2] == [None, None] and faults[2] is not None
    assert (faults[2].kind, faults[2].drive) == ("encoder_inconsistent", j + 1)


@pytest.mark.parametrize("impl", IMPLS)
def test_bridged_readings_are_not_tested_for_consistency_and_hold_the_count(tracked, impl):
    """A cycle whose q bridges a missing TPDO (``bridged=True``) is no reading: a bridged drive
    0.4 mm off (an extrapolation over a long gap) is neither a fault nor counted, and the count
    the fresh cycles around it built is held, not cleared: over, bridged, over, over is the fault
    at the third reading over the window (``encoder_residual_cycles`` 3)."""
    cfg, tr, Qm, F, SAT = tracked
    j = 1
    kf = int(np.argmax(np.abs(tr.qdot[:, j])))
    s = _arrow_monitor(cfg, impl)
    for n, k in enumerate(range(kf, kf + 20)):
        q = Qm[k].copy()
        q[j] -= 4e-4
        assert s.check(q, tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k], True) is None, n
    assert int(s.residual_cycles[0]) == 0
    faults = []
    for n, k in enumerate(range(kf, kf + 4)):
        q = Qm[k].copy()
        q[j] -= 4e-4
        faults.append(s.check(q, tr.q[k], tr.qdot[k], F[k], SAT[k], True, tr.R[k], n == 1))
    assert faults[:3] == [None, None, None] and faults[3] is not None
    assert (faults[3].kind, faults[3].drive) == ("encoder_inconsistent", j + 1)


def test_a_pose_error_is_a_following_error_not_an_inconsistent_encoder(monitor, model):
    """The robot 3 mm off its held pose (in x, then in z): every reading is consistent with that
    pose, so the residual stays second order (under 5 um) and the following error (window 1 mm
    here) is named."""
    s = monitor(encoder_residual_m=5e-5, following_error_m=0.001)
    X = np.array([0.05, 0.02, -0.30, 0.1])
    q_d, R = model.inverse_kinematics(X), model.projector(X)
    for axis in (0, 2):
        dX = np.zeros(4)
        dX[axis] = 0.003
        q = model.inverse_kinematics(X + dX)
        assert np.max(SafetyMonitor._residuals(q, q_d, R)[0]) < 5e-6
        f = s.check(q, q_d, np.zeros(N), np.zeros(N), NOSAT, True, R)
        assert f.kind == "following_error", f


def test_no_consistency_check_before_homing_nor_with_R_the_identity(monitor, model):
    """Unhomed readings are raw (offsets unknown: no pose explains them) and homing's reference
    has R = I (no redundancy to use): neither is checked (one cycle over the window a fault here)."""
    s = monitor(encoder_residual_m=5e-5, encoder_residual_cycles=1)
    X = np.array([0.05, 0.02, -0.30, 0.1])
    q_d, R = model.inverse_kinematics(X), model.projector(X)
    q = q_d.copy()
    q[2] += 0.001                                  # 1 mm that no pose explains
    assert s.check(q, q_d, np.zeros(N), np.zeros(N), NOSAT, True, R).kind == "encoder_inconsistent"
    assert s.check(q, q_d, np.zeros(N), np.zeros(N), NOSAT, True, np.eye(N)) is None
    assert s.check(q, q_d, np.zeros(N), np.zeros(N), NOSAT, True) is None
    s.check_limits = False
    assert s.check(q, q_d, np.zeros(N), np.zeros(N), NOSAT, True, R) is None


def test_the_forecasts_are_the_counters_rules_and_count_nothing():
    """feedback_limit_reached and overrun_limit_reached say what count_feedback and count_overrun
    would return, without counting."""
    s = make_monitor("kernel")
    rng = np.random.default_rng(3)
    for _ in range(200):
        fresh = rng.random(N) < 0.4
        overran = int(rng.integers(0, 2))
        before = s.missing_cycles.copy()
        forecast = (s.feedback_limit_reached(fresh), s.overrun_limit_reached(overran))
        assert np.array_equal(s.missing_cycles, before)
        got = (s.count_feedback(fresh) is not None, s.count_overrun(overran) is not None)
        assert forecast == got
        if any(got):
            s.reset()
