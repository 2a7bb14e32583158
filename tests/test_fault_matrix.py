"""The fault matrix: every kind of fault the soft plant injects (``sim_plant.faults``), during the
reference trajectory, over CAN in lockstep (the daemon's Cycle, the driver, six simulated drives).

For each: the daemon's fault (kind and drive), its reaction (quick stop: every drive braked; a
controlled stop: the reference decelerating along its path) within the cycles docs/faults.md's matrix
gives, no motion afterwards beyond the stopping distance, the recording on disk (the daemon's
``TelemetryWriter`` on the cycle's telemetry ring, as the supervisor runs it) ending at the fault's
row, the flight recorder's file, and ``reset`` bringing the daemon back to ``ready``.  Each test
prints its measured figures (``pytest -s``); docs/faults.md's matrix carries them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_model
from arrowd.loop.cycle import Cycle
from arrowd.telemetry import TelemetryLayout, TelemetryRing, TelemetryWriter, load_run
from arrowd.trajectory import plan_moves, reference_trajectory

import cyclehelp
from cyclehelp import assume_homed, run_until, sim_config

#: cycles of the trajectory before the fault (0.6 s: the first move is under way)
FAULT_AFTER = 3000
#: cycles watched for the fault to come and for the robot to come to rest after it (5 s at most)
WATCH = 25000
#: at rest: no carriage moves more than STILL_M over STILL_WINDOW cycles
STILL_WINDOW = 1000
STILL_M = 5e-6
#: the flight recorder's length in the tests (0.5 s)
FLIGHT_ROWS = 2500


class Rig:
    """The cycle on the soft plant with the telemetry ring and the supervisor's writer."""

    def __init__(self, tmp_path, extra: str = ""):
        self.cfg = cfg = sim_config(extra)
        self.model = load_model(cfg)
        self.hw = CanopenHardware.from_config(cfg, self.model, seed=7)
        self.layout = TelemetryLayout(self.model.n_joints)
        self.ring = TelemetryRing.create(self.layout, capacity=1 << 14)
        self.dt = cfg.loop.period_s
        self.writer = TelemetryWriter(self.ring, self.layout, flight_rows=FLIGHT_ROWS,
                                      flight_dir=tmp_path / "flight")
        self.cyc = Cycle(cfg, self.model, self.hw, telemetry=self.ring)
        cyclehelp.OPEN.append(self.cyc)
        self.cyc.open()
        run_until(self.cyc, lambda c: c.state == "disabled", 10)
        self.plant = self.hw.plant.dynamics
        self.sim = self.hw.plant
        self.fault_event = None
        self.record = None
        self.flight = None

    def step(self, n: int = 1) -> None:
        """n cycles; the writer drains as the supervisor's thread does, and a fault event is
        handled as the supervisor handles it (the recording ends at its row, the flight file)."""
        cyc = self.cyc
        for _ in range(n):
            cyc.step()
            if cyc.events:
                for e in list(cyc.events):
                    if e.topic == "fault" and self.fault_event is None:
                        self.fault_event = e.payload
                        self.record, self.flight = self.writer.on_fault(
                            {k: e.payload.get(k) for k in ("kind", "drive", "message")}, e.payload["row_index"])
                cyc.events.clear()
            if cyc.cycles % 50 == 0:
                self.writer.drain()

    def close(self) -> None:
        self.cyc.shutdown()
        self.writer.close()
        self.ring.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def _trajectory(rig):
    start, moves, rests = reference_trajectory(2)
    return plan_moves(rig.model, rig.cyc.pose, moves, rig.dt, rest_before_s=0.1, rest_between_s=0.1,
                      rest_after_s=0.2)


def _start_run(rig, tmp_path):
    cyc = rig.cyc
    assume_homed(cyc, rig.plant)
    cyc.submit("enable")
    run_until(cyc, lambda c: c.state == "ready", 200)
    rig.writer.start(tmp_path / "run.npz", {"method": "run"})
    rig.writer.keep_from(rig.ring.write_count)
    traj = _trajectory(rig)
    cyc.submit("run", trajectory=traj)
    rig.step(FAULT_AFTER)
    assert cyc.state == "running"
    return traj


def _moving_mass(rig) -> float:
    m_as, m_ap, m_p, _ = rig.model.theta_true
    return rig.model.n_joints * (m_as + m_ap) + m_p + rig.plant.payload_kg


def _quick_stop_distance(rig, v: float, late_s: float) -> float:
    """Braking distance of the carriages from speed v with every brake at its saturation (the
    robot's whole moving mass on the six brakes), after ``late_s`` at v before they engage, plus
    the brakes' own give (saturation / stiffness)."""
    p = rig.cfg.plant
    a = rig.model.n_joints * p.brake_force_n / _moving_mass(rig)
    return v * v / (2.0 * a) + late_s * v + p.brake_force_n / p.brake_stiffness_n_per_m


# kind -> (extra keys, daemon fault kind, its drive, reaction, worst-case detection cycles or None)
CASES = {
    "emcy": ({}, "emcy", 3, "quick_stop", 2),
    "heartbeat_stop": ({}, "heartbeat_lost", 3, "quick_stop", None),       # the timeout: computed
    "tpdo_drop": ({"count": 20}, "feedback_missing", 3, "quick_stop", None),
    "bus_off": ({}, "feedback_missing", 1, "quick_stop", None),
    "blocked": ({}, "following_error", 3, "controlled_stop", 500),
    "payload": ({"kg": 60.0}, "force_saturation", 6, "controlled_stop", 2500),
    "encoder_jump": ({"metres": 0.005}, "encoder_inconsistent", 3, "quick_stop", None),   # + the cycles it must last
    "position_freeze": ({}, "encoder_inconsistent", 3, "quick_stop", None),   # from the speed: computed
}


def _detection_bound(rig, kind: str, bound, at_fault):
    if bound is not None:
        return bound
    lasting = rig.cfg.safety.encoder_residual_cycles - 1     # over the window this many more cycles
    if kind == "encoder_jump":
        return 2 + lasting
    if kind == "position_freeze":
        # the frozen reading falls behind by |qdot_d| dt a cycle; the normalized residual sees
        # sqrt((I - R)_jj) of it (arrowd.safety) and fires past safety.encoder_residual_m
        v, R = at_fault
        rate = math.sqrt(1.0 - R[2, 2]) * abs(v[2]) * rig.dt
        return int(math.ceil(rig.cfg.safety.encoder_residual_m / rate)) + 1 + lasting
    if kind == "heartbeat_stop":                 # the master's timeout plus one heartbeat period
        from arrowd.config.bus import network_settings

        d = network_settings(rig.cfg).drives[2]
        return int(math.ceil((d.heartbeat_timeout_ms + d.heartbeat_ms) * 1e-3 / rig.dt)) + 2
    return rig.cfg.safety.feedback_missing_cycles + 1


def _reaction_bound(rig, kind: str, reaction: str) -> int:
    """Cycles from the fault to the reaction: the quick stop's controlword goes out at the end of
    the fault's cycle and acts at the next SYNC; a controlled stop starts in the fault's cycle.  On
    a bus that is off nothing reaches the drives: they stop on their own once the master's
    heartbeat is missing for 0x1016's time (drives.*.master_timeout_ms)."""
    if kind == "bus_off":
        from arrowd.config.bus import network_settings

        d = network_settings(rig.cfg).drives[0]
        return int(math.ceil(d.master_timeout_ms * 1e-3 / rig.dt)) + 2
    return 2 if reaction == "quick_stop" else 0


@pytest.mark.parametrize("kind", list(CASES))
def test_fault_during_the_reference_trajectory(kind, rig, tmp_path):
    extra, fault_kind, drive, reaction, bound = CASES[kind]
    cyc, plant = rig.cyc, rig.plant
    _start_run(rig, tmp_path)
    rig.sim.add_fault(kind, drive=0 if kind == "payload" else 3, **extra)
    at_fault = (cyc.reference.qdot_d.copy(), cyc.reference.R.copy())   # the last sample before it
    k0 = cyc.cycles
    n_detect = n_react = None
    q_at = v_at = None
    ref_q = []
    Q = []
    X = []
    n_still = None
    for k in range(WATCH):
        rig.step()
        Q.append(plant.q.copy())
        X.append(plant.X.copy())
        if n_detect is not None and n_react is not None and len(Q) - n_detect > STILL_WINDOW \
                and k % 250 == 0 and np.max(np.abs(np.array(Q[-STILL_WINDOW:]) - Q[-1])) < STILL_M:
            n_still = cyc.cycles - k0 - n_detect
            break
        if n_detect is None and cyc.state == "fault":
            n_detect = cyc.cycles - k0
            q_at, v_at = plant.q.copy(), float(np.max(np.abs(plant.qdot)))
        if n_detect is not None:
            if cyc.reference.active:
                ref_q.append(cyc.reference.q_d.copy())
            if n_react is None:
                braked = all(d.braked for d in rig.sim.drives)
                stopping = cyc.reference.mode in ("stopping", "hold")
                if (reaction == "quick_stop" and braked) or (reaction == "controlled_stop" and stopping):
                    n_react = cyc.cycles - k0 - n_detect
    assert n_detect is not None, f"no fault within {WATCH} cycles of {kind}"
    f = cyc.fault
    print(f"\n{kind}: fault {f.kind} drive {f.drive} after {n_detect} cycles, reaction {reaction} "
          f"{n_react} cycles later, at rest {n_still} cycles after the fault; speed at the fault {v_at:.3f} m/s")
    assert (f.kind, f.drive) == (fault_kind, drive), f
    assert n_detect <= _detection_bound(rig, kind, bound, at_fault)
    assert n_react is not None and n_react <= _reaction_bound(rig, kind, reaction)

    # no motion beyond the stopping distance, then at rest
    Q = np.array(Q)
    i0 = n_detect - 1
    travel = np.max(np.abs(Q[i0:] - q_at), axis=0)
    if reaction == "quick_stop":
        limit = np.full(6, _quick_stop_distance(rig, v_at, (n_react + 1) * rig.dt))
    else:
        ref_q = np.array(ref_q)
        ref_travel = np.max(np.abs(ref_q - ref_q[0]), axis=0) if len(ref_q) else np.zeros(6)
        window = rig.cfg.safety.following_error_m + rig.cfg.safety.following_error_per_speed_s * v_at
        limit = ref_travel + window
    print(f"  travel after the fault {np.round(travel * 1e3, 3).tolist()} mm, "
          f"stopping distance {np.round(limit * 1e3, 3).tolist()} mm")
    assert np.all(travel <= limit), (travel, limit)
    # the platform: how far its reference point goes after the fault, and its rotation
    X = np.array(X)
    moved = float(np.max(np.linalg.norm(X[i0:, :3] - X[i0, :3], axis=1)))
    turned = float(np.max(np.abs(X[i0:, 3] - X[i0, 3])))
    print(f"  platform after the fault: {moved * 1e3:.3f} mm, {math.degrees(turned):.4f} deg")
    if reaction == "quick_stop":            # on the brakes: no farther than a carriage's stop
        assert moved <= limit[0]
    assert n_still is not None, f"still moving {WATCH} cycles after the fault"

    # the recording on disk ends at the fault's row; the flight recorder has the second before it
    assert rig.record is not None and rig.record.error is None
    run = load_run(rig.record.path)
    assert run.meta["fault"]["kind"] == fault_kind
    fault_cycle = k0 + n_detect
    assert run["cycle"][-1] == fault_cycle and np.all(np.diff(run["cycle"]) == 1)
    assert run.meta["dropped_rows"] == 0
    flight = load_run(rig.flight)
    np.testing.assert_array_equal(flight["cycle"], np.arange(fault_cycle - FLIGHT_ROWS + 1, fault_cycle + 1))

    # reset brings the daemon back
    rig.sim.clear_faults()
    rig.step(1000)                  # the bus or the drive repaired: its heartbeats are back
    cyc.submit("reset")
    rig.step(10)
    run_until(cyc, lambda c: c.state == "disabled", 2000)
    cyc.submit("enable")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 3000)
    assert cyc.state == "ready", cyc.fault


def test_sdo_silent_during_a_run_changes_nothing_in_the_cycle(rig, tmp_path):
    """The cycle sends no SDO: a drive deaf to SDO runs the trajectory to its end."""
    traj = _start_run(rig, tmp_path)
    rig.sim.add_fault("sdo_silent", drive=3)
    run_until(rig.cyc, lambda c: c.state != "running", len(traj))
    assert rig.cyc.state == "ready" and rig.cyc.fault is None


def test_sdo_silent_at_power_on_fails_the_start_naming_the_drive():
    import time

    from cyclehelp import plant_cycle

    t0 = time.monotonic()
    with pytest.raises(Exception, match=r"node 3|drive 3|q3") as info:
        plant_cycle("plant:\n  faults:\n    - {at: 0, drive: 3, kind: sdo_silent}\n")
    print(f"\nsdo_silent at power-on: {type(info.value).__name__}: {info.value} "
          f"({time.monotonic() - t0:.1f} s)")


def test_tpdo_drops_at_a_low_rate_are_bridged_without_a_fault(rig, tmp_path):
    """Each SYNC of drive 3 unanswered with probability 0.2: the cycle bridges the gaps (missed
    feedback counted), no fault, the run ends."""
    traj = _start_run(rig, tmp_path)
    rig.sim.add_fault("tpdo_drop", drive=3, rate=0.2)
    missed = rig.cyc.missed_feedback
    run_until(rig.cyc, lambda c: c.state != "running", len(traj))
    assert rig.cyc.state == "ready" and rig.cyc.fault is None
    n = len(traj) - FAULT_AFTER
    assert 0.15 * n < rig.cyc.missed_feedback - missed < 0.25 * n


def test_the_daemons_death_makes_the_drives_quick_stop_on_their_own(rig, tmp_path):
    """The master stops in the middle of the trajectory (no frame any more): each drive keeps its
    last force until its watch of the master's heartbeat (0x1016:01, drives.*.master_timeout_ms)
    fires, then 0x6007 = quick stop (config/arrow.yaml) brakes it.  (The daemon's side of a dead
    cycle process, ``cycle_process_died`` and the restart by ``reset``: tests/test_daemon_process.py.)"""
    from arrowd.config.bus import network_settings
    from drivers.cia402 import State
    from sim_plant.drives import EMCY_HEARTBEAT

    _start_run(rig, tmp_path)
    sim, plant = rig.sim, rig.plant
    settings = network_settings(rig.cfg).drives
    assert all(d.abort_connection == "quick_stop" for d in settings)
    assert all(int(d.get(0x6007)) == 3 for d in sim.drives)              # what the master wrote
    assert all(d.get(0x1016, 1) & 0xFFFF == s.master_timeout_ms for d, s in zip(sim.drives, settings))
    q0, v0 = plant.q.copy(), float(np.max(np.abs(plant.qdot)))
    n_braked = None
    Q = []
    for k in range(5000):                                 # 1 s without the master
        sim.run_alone(rig.dt)
        Q.append(plant.q.copy())
        if n_braked is None and all(d.braked for d in sim.drives):
            n_braked = k + 1
    timeout = max(s.master_timeout_ms for s in settings) * 1e-3
    print(f"\ndaemon death: every drive braked {n_braked} cycles after the last frame "
          f"(0x1016 timeout {timeout * 1e3:.0f} ms); speed then {v0:.3f} m/s")
    assert n_braked is not None and n_braked <= int(math.ceil(timeout / rig.dt)) + 2
    assert all(d.state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED) for d in sim.drives)
    assert all(d.error_code == 0 or d.error_code == EMCY_HEARTBEAT for d in sim.drives)
    Q = np.array(Q)
    travel = np.max(np.abs(Q - q0))
    limit = _quick_stop_distance(rig, v0, n_braked * rig.dt)
    print(f"  travel after the death {travel * 1e3:.3f} mm, stopping distance {limit * 1e3:.3f} mm")
    assert travel <= limit
    assert np.max(np.abs(Q[-STILL_WINDOW:] - Q[-1])) < STILL_M
