"""The homing sequence on its own (arrowd.homing): no bus, no plant; carriages that follow the
reference one cycle late (the loop's transport delay), home switches at their true positions."""

import math

import numpy as np
import pytest

from arrowd.config.daemon import HomingConfig
from arrowd.homing import CoordinatedHoming
from arrowd.states import HomingPhase as P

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
                      timeout_s=60.0, accel_m_s2=0.5, home_move_s=1.0, approach_speed_m_s=0.05, range_m=None)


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
