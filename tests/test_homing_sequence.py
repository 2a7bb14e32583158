"""The homing sequence on its own (arrowd.homing): no bus, no plant; carriages that follow the
reference one cycle late (the loop's transport delay), home switches at their true positions; from
poses over the whole workspace, the carriages where the reference robot's kinematics put them."""

import math
from dataclasses import replace

import numpy as np
import pytest

from arrowd.config import load_config, load_model
from arrowd.config.daemon import HomingConfig
from arrowd.homing import CoordinatedHoming, HomingError
from arrowd.homing_geometry import search_geometry
from arrowd.states import HomingPhase as P

from conftest import ROOT

DT = 2e-4
SWITCH_M = np.array([-0.77200, 0.78230, -0.49239, -0.49199, -0.77210, 0.78218])   # config/arrow.yaml
#: the config's speeds with the earlier, gentler acceleration (0.05 m/s^2), tests/vcan/cell.yaml's
#: fast one; both with the approach speed and range of the dataclass's defaults
DEFAULT = HomingConfig(search_speed_m_s=0.005, latch_speed_m_s=0.0004, backoff_m=0.0004, max_travel_m=0.03,
                       timeout_s=60.0, accel_m_s2=0.05, home_move_s=1.0)
FAST = HomingConfig(search_speed_m_s=0.03, latch_speed_m_s=0.02, backoff_m=0.0004, max_travel_m=0.03,
                    timeout_s=60.0, accel_m_s2=1.0, home_move_s=0.04)
#: the config's defaults (arrowd.config.daemon.parse_homing): the daemon's homing from any start,
#: without the caps (the robot's geometry bounds the search)
RANGED = HomingConfig(search_speed_m_s=0.005, latch_speed_m_s=0.0004, backoff_m=0.0004, max_travel_m=None,
                      timeout_s=60.0, accel_m_s2=0.5, home_move_s=1.0, approach_speed_m_s=0.05, range_m=None,
                      pre_search_speed_m_s=0.1)


def approach_bound(distance_m: float, v0: float, cfg: HomingConfig, v_max: float) -> int:
    """Cycles a trapezoidal approach needs at most: stop from v0 (the way back over its braking
    distance included: the clear phase ends at the approach speed), accelerate, cruise, brake; plus 20."""
    a = cfg.accel_m_s2
    overshoot = v0 * v0 / (2.0 * a)
    return int((abs(v0) / a + 2.0 * v_max / a + (abs(distance_m) + overshoot) / v_max) / DT) + 20


def run_homing(cfg: HomingConfig, start_m: np.ndarray):
    """(homing, [(phase, cycles in it, s and v at its start, its target)]) of a whole sequence."""
    h = CoordinatedHoming(cfg, SWITCH_M, DT)
    q = start_m.copy()
    h.start(q, q > SWITCH_M)
    phases = [[h.phase, 0, h.s, h.v, h._target_s]]
    for _ in range(int(cfg.timeout_s / DT)):
        q_next = h.q_d.copy()                       # where the carriages are one cycle later
        h.step(q, q > SWITCH_M)
        q = q_next
        if h.phase != phases[-1][0]:
            phases.append([h.phase, 0, h.s, h.v, h._target_s])
        phases[-1][1] += 1
        if h.done:
            return h, phases
    raise AssertionError(f"homing not done after {cfg.timeout_s} s: phase {h.phase}")


@pytest.mark.parametrize("cfg", [DEFAULT, FAST, RANGED], ids=["default", "fast", "ranged"])
def test_every_approach_stops_on_its_target_within_a_trapezoids_time(cfg):
    """From 25 starts below and above the switches: BACKOFF and CLEAR_BACKOFF end at rest on their
    target in the time of one trapezoidal motion (the sampled braking curve used to end in a
    three-step cycle around the target that crept on for some 60000 cycles)."""
    rng = np.random.default_rng(4)
    for start in rng.uniform(-0.004, 0.002, size=25):
        h, phases = run_homing(cfg, SWITCH_M + start + rng.uniform(-2e-4, 0.0, size=6))
        seen = {p[0] for p in phases}
        assert P.BACKOFF in seen and P.LATCH in seen
        for k, (phase, cycles, s0, v0, _) in enumerate(phases[:-1]):
            if phase in (P.BACKOFF, P.CLEAR_BACKOFF):
                target = phases[k][4]
                # the clear's backoff at the search speed, the backoff before the latch pass at the
                # approach speed (it may be a long way back when the edges lie far apart)
                v_max = cfg.search_speed_m_s if phase is P.CLEAR_BACKOFF else cfg.approach_speed_m_s
                bound = approach_bound(target - s0, v0, cfg, v_max)
                assert cycles <= bound, (start, phase, cycles, bound)
                assert phases[k + 1][2] == target and phases[k + 1][3] == 0.0     # at rest, on it
        assert np.all(np.isfinite(h.offsets_m))
        # a follower one cycle late latches within a cycle of motion of the true offsets (zero here)
        assert np.max(np.abs(h.offsets_m)) <= 1.5 * cfg.latch_speed_m_s * DT + 1e-12, h.offsets_m
        assert math.isclose(h.v, 0.0) and h.phase is P.DONE


def test_the_config_defaults_are_the_ranged_sequence():
    """``RANGED`` above is what an empty ``homing:`` section gives."""
    from arrowd.config.daemon import parse_homing
    from arrowd.config.reader import Section

    assert parse_homing(Section({}, "homing", "<test>")) == RANGED


def test_a_stop_during_homing_ends_when_the_carriages_are_at_rest_not_only_the_reference():
    """Carriages lagging the reference (a first-order lag of 20 ms, a sluggish joint PD): a stop at
    the approach speed ends (``aborted``: the drives are disabled then) only once they have moved
    less than REST_M within REST_WINDOW_S; the reference alone was at rest some 50 ms earlier, the
    carriages then still moving at about 2 mm/s."""
    h = CoordinatedHoming(RANGED, SWITCH_M, DT)
    q = SWITCH_M - 0.2                                      # far below: the approach speed
    h.start(q, q > SWITCH_M)
    tau = 0.02
    for _ in range(int(1.5 / DT)):                          # at the approach speed by now
        h.step(q, q > SWITCH_M)
        q = q + (h.q_d - q) * DT / tau
    assert h.v == pytest.approx(RANGED.approach_speed_m_s)
    h.abort()
    ref_rest_at = None
    prev = q.copy()
    for k in range(int(2.0 / DT)):
        h.step(q, q > SWITCH_M)
        prev, q = q, q + (h.q_d - q) * DT / tau
        if ref_rest_at is None and h.v == 0.0:
            ref_rest_at = k
            speed_then = float(np.max(np.abs(q - prev))) / DT
        if h.phase is P.ABORTED:
            break
    assert h.phase is P.ABORTED
    assert speed_then > 1e-3                                 # moving when the reference stopped
    assert float(np.max(np.abs(q - prev))) / DT < 2e-4       # at rest when the stop ended
    assert (k - ref_rest_at) * DT >= h.REST_WINDOW_S


# ---------------------------------------------------------------------- from any pose of the workspace
CFG = load_config(ROOT / "config" / "sim.yaml")
MODEL = load_model(CFG)
GEOMETRY = search_geometry(MODEL, CFG.robot)
WS = CFG.robot.workspace
#: a quick homing for the sequence's logic over the workspace (fewer cycles, the same phases): the
#: carriages follow one cycle late, so a coarse edge is at most 2 v dt = 0.4 mm late (< backoff_m)
QUICK = HomingConfig(search_speed_m_s=0.1, latch_speed_m_s=0.01, backoff_m=0.001, max_travel_m=None,
                     timeout_s=60.0, accel_m_s2=10.0, home_move_s=0.3, approach_speed_m_s=1.0)


def home_from(X, cfg: HomingConfig = QUICK, geometry=GEOMETRY, switch_m=None, dead=None, stuck=None,
              seed: int = 0):
    """Home the robot from true pose X with random encoder offsets, the carriages one cycle behind
    the reference (a pure x translation: q = q(X) + s); ``dead`` axis's switch never on, ``stuck``
    axis's always on.  (homing, offsets, platform x lowest and highest, cycles, error or None)."""
    switch_m = CFG.robot.home_switch_m if switch_m is None else switch_m
    q0 = MODEL.inverse_kinematics(np.asarray(X, dtype=float))
    offsets = np.random.default_rng(seed).uniform(-0.03, 0.03, 6)

    def switches(q):
        on = q > switch_m
        if dead is not None:
            on[dead - 1] = False
        if stuck is not None:
            on[stuck - 1] = True
        return on

    h = CoordinatedHoming(cfg, np.asarray(CFG.robot.home_switch_m), DT, geometry)
    q = q0.copy()
    h.start(q + offsets, switches(q))
    x_lo = x_hi = float(X[0])
    for k in range(int(cfg.timeout_s / DT)):
        q_next = h.q_d - offsets                  # where the carriages are one cycle later
        try:
            h.step(q + offsets, switches(q))
        except HomingError as exc:
            return h, offsets, x_lo, x_hi, k, exc
        q = q_next
        x = float(X[0] + q[0] - q0[0])
        x_lo, x_hi = min(x_lo, x), max(x_hi, x)
        if h.done:
            return h, offsets, x_lo, x_hi, k, None
    raise AssertionError(f"homing not done after {cfg.timeout_s} s: phase {h.phase}")


def corners(theta_deg):
    return [(x, y, z, math.radians(t)) for x in WS.x_m for y in WS.y_m for z in WS.z_m for t in theta_deg]


def assert_homed_inside(X, cfg=QUICK):
    h, offsets, x_lo, x_hi, k, exc = home_from(X, cfg)
    assert exc is None, (X, exc)
    assert h.phase is P.DONE and k * DT < cfg.timeout_s
    # a follower one cycle late latches within a cycle of motion of the true offsets
    np.testing.assert_allclose(h.offsets_m, -offsets, atol=1.5 * cfg.latch_speed_m_s * DT)
    # the platform stayed in the workspace's x range (y, z, theta do not change)
    assert WS.x_m[0] - 1e-9 <= x_lo and x_hi <= WS.x_m[1] + 1e-9, (X, x_lo, x_hi)


@pytest.mark.parametrize("X", [
    (0.35, 0.05, -0.25, math.radians(12)),           # the pose: every switch on
    (0.40, 0.08, -0.22, math.radians(20)),           # a corner, every switch on: the clear's longest way
    (-0.40, -0.08, -0.40, math.radians(-20)),        # the opposite corner, every switch off
    (0.0, 0.0, -0.30, 0.0),                           # X0: the switches a few mm ahead
], ids=["issue_pose", "corner_all_on", "corner_all_off", "home_pose"])
def test_homing_from_poses_of_the_workspace_finds_every_offset_and_stays_inside(X):
    """Unhomed, from anywhere in the workspace: the switch edges of an x translation lie up to some
    0.22 m apart there (the fixed 30 mm after the first edge failed from the issue's pose); the
    sequence finds all six, latches them, and never takes the platform out of the workspace."""
    assert_homed_inside(X)


def test_homing_from_every_corner_of_the_workspace_at_theta_20_deg():
    """The wider grid: the 16 corners of the workspace box (theta at +-20 deg) and the box's
    middle; and the corner with the longest sequence at the config's own speeds (some 32 s of the
    60 s homing.timeout_s)."""
    for X in corners((-20.0, 20.0)) + [(0.0, 0.0, -0.31, 0.0)]:
        assert_homed_inside(X)
    assert_homed_inside((0.4, 0.08, -0.4, math.radians(20)), CFG.homing)


def test_the_search_geometry_holds_the_edges_of_any_pose_of_the_workspace():
    """The windows from the 5-point grid hold the switch edges (platform x) and the gaps between
    them of 2000 random poses of the workspace, and the search's x range is the workspace's (the
    rail travel, +-1.35 m, is wider than the carriages need)."""
    rng = np.random.default_rng(3)
    lo = [WS.x_m[0], WS.y_m[0], WS.z_m[0], WS.theta_rad[0]]
    hi = [WS.x_m[1], WS.y_m[1], WS.z_m[1], WS.theta_rad[1]]
    X = rng.uniform(lo, hi, size=(2000, 4))
    edge = X[:, :1] + np.asarray(CFG.robot.home_switch_m) - MODEL.inverse_kinematics(X)
    g = GEOMETRY
    assert np.all(edge >= g.edge_lo) and np.all(edge <= g.edge_hi)
    gap = edge[:, :, None] - edge[:, None, :]
    assert np.all(gap >= g.gap_lo) and np.all(gap <= g.gap_hi)
    assert (g.x_lo, g.x_hi) == tuple(WS.x_m) and "workspace" in g.x_hi_why
    assert 0.15 < float(np.max(np.max(edge, axis=1) - np.min(edge, axis=1))) < 0.25   # the spread
    # shorter rails (+-1.2 m): carriage 2 (and 6), 0.864 m ahead of the platform at most, would pass
    # the rail's end with the platform beyond x = 0.336 m; the search keeps below that
    short = search_geometry(MODEL, replace(CFG.robot, rail_travel_m=(-1.2, 1.2)))
    q = MODEL.inverse_kinematics(X) - X[:, :1]
    assert 0.33 < short.x_hi <= 1.2 - float(np.max(q[:, 1])) < 0.35      # none of the poses passes
    assert short.x_hi_why.startswith("axis 2's rail travel") and short.x_lo == -short.x_hi


def test_a_dead_switch_far_from_home_is_named_within_its_window_and_inside_the_workspace():
    X = (-0.3, 0.05, -0.3, math.radians(10))
    h, offsets, x_lo, x_hi, k, exc = home_from(X, dead=4)
    assert isinstance(exc, HomingError) and exc.drive == 4
    assert "axis 4" in str(exc) and "no home switch" in str(exc) and "dead switch" in str(exc)
    q0 = MODEL.inverse_kinematics(np.asarray(X))
    true_edge_x = X[0] + CFG.robot.home_switch_m[3] - q0[3]          # where it should have risen
    assert x_hi > true_edge_x                                        # it went past that
    assert x_hi - true_edge_x < GEOMETRY.edge_hi[3] - GEOMETRY.edge_lo[3]   # not past its window
    assert x_hi <= WS.x_m[1]


def test_a_switch_stuck_on_is_named_and_the_clear_stays_inside_the_workspace():
    h, offsets, x_lo, x_hi, k, exc = home_from((0.1, -0.05, -0.35, math.radians(-15)), stuck=2)
    assert isinstance(exc, HomingError) and exc.drive == 2
    assert "axis 2: home switch still on" in str(exc) and "-x" in str(exc)
    assert x_lo >= WS.x_m[0]


def test_where_no_safe_search_exists_homing_refuses_naming_the_axis_and_why():
    """A cell whose axis-4 switch sits 0.35 m further out: from some poses its edge lies beyond the
    workspace's x range.  Switches that fit no pose of the workspace are refused at the first
    step, before any motion; a search that could only go on past x = 0.40 m stops short of it."""
    switch_m = np.array(CFG.robot.home_switch_m, dtype=float)
    switch_m[3] += 0.35
    g = search_geometry(MODEL, replace(CFG.robot, home_switch_m=switch_m))
    # axis 4 on (platform x above 0.19 m for any pose) and axis 1 off (below 0.09 m): no such pose
    h = CoordinatedHoming(QUICK, switch_m, DT, g)
    on = np.array([False, False, False, True, False, False])
    h.start(np.zeros(6), on)
    with pytest.raises(HomingError, match=r"axis 4: no safe search: the home switches fit no pose"):
        h.step(np.zeros(6), on)
    assert h.s == 0.0 and h.v == 0.0
    # from a pose where axis 4's edge is at x = 0.45 m, past the workspace
    X = (0.0, 0.08, -0.22, math.radians(20))
    h, offsets, x_lo, x_hi, k, exc = home_from(X, geometry=g, switch_m=switch_m)
    assert isinstance(exc, HomingError) and exc.drive == 4, exc
    assert "axis 4: no safe search further in +x" in str(exc) and "workspace's x range" in str(exc)
    assert x_hi <= WS.x_m[1]
