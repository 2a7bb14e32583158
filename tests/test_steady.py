"""The cycle's steady path (arrowd.loop.steady): the same numbers as the phases, bit for bit.

Each run is the daemon's cycle on the soft plant over CAN (lockstep), once with the steady path
(the default) and once with ``Cycle.take_steady_path = False`` (every cycle through the phases,
which call the same kernels one by one, with the events, requests and state changes between them),
from the same seed: every cycle's q, force and status header, every telemetry row
(but its timing columns) and the status timing count must be equal, and the steady run must have taken the
steady path for nearly every cycle of the motion.
"""

import numpy as np
import pytest

from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_model
from arrowd.loop.cycle import Cycle
from arrowd.loop.shared import LAYOUT as LAYOUT_HEADER
from arrowd.telemetry import TelemetryLayout, TelemetryRing
from arrowd.trajectory import Move
from arrowd.trajectory.check import check_limits
from arrowd.trajectory.plan import joint_block, moves_plan
from arrowd.trajectory.ring import RingTrajectory
from arrowd.trajectory.stream import TrajectoryStreamer

from cyclehelp import OPEN, QUICK_HOMING, assume_homed, enable_and_hold, sim_config

TARGET = (0.04, 0.01, -0.29, 0.03)
LAYOUT = TelemetryLayout(6)
#: telemetry columns that are the cycle's timing (differ between any two runs)
TIMING = [LAYOUT.column("compute_us"), LAYOUT.column("latency_us")]


def _cycle(extra: str, steady: bool, rings: list):
    cfg = sim_config(extra)
    model = load_model(cfg)
    hw = CanopenHardware.from_config(cfg, model, seed=3)
    ring = TelemetryRing.create(LAYOUT, capacity=1 << 16)
    rings.append(ring)
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    if not steady:
        cyc.take_steady_path = False
    OPEN.append(cyc)
    cyc.open()
    for _ in range(10000):
        cyc.step()
        if cyc.state == "disabled":
            break
    return cyc, hw.plant.dynamics


def _limits(cyc):
    cfg = cyc.cfg
    return lambda blk, k0, before, after: check_limits(cyc.model, blk, cfg.safety, cfg.control.force_limit_n,
                                                       k0, hold_before=before, hold_after=after)


def _take_events(cyc, events: list) -> None:
    """The cycle's events taken after each step, as the cycle process takes them (so the steady
    cycles without one write the status header themselves); kept in ``events``."""
    if cyc.events:
        events.extend(cyc.events)
        cyc.events.clear()


def _run(extra: str, steady: bool, *, streamed: bool = False, jam: tuple | None = None,
         freeze: tuple | None = None, overruns: dict | None = None, faults: dict | None = None):
    """(q and force per cycle, telemetry rows, the cycle, steady cycles of the run, cycles of the
    run, motion cycles).  ``overruns``: {cycle of the run: deadlines the cycle before it ran past};
    ``faults``: {cycle of the run: the plant fault's keywords}."""
    rings: list = []
    cyc, plant = _cycle(extra, steady, rings)
    try:
        enable_and_hold(cyc, plant)
        plan = moves_plan(cyc.pose.copy(), [Move(TARGET, 0.3), Move(tuple(cyc.pose), 0.3)], cyc.dt)
        st = tr = None
        if streamed:
            st = TrajectoryStreamer(cyc.model, plan, _limits(cyc), block_samples=250, slots=3,
                                    start_budget_s=0.0, ahead_margin=1.0)
            st.prepare()
            tr = RingTrajectory.attach(st.ring.descriptor())
            cyc.submit("run", trajectory=tr)
        else:
            cyc.submit("run", trajectory=joint_block(cyc.model, plan, 0, plan.n_samples))
        rows, moving, events = [], 0, []
        before = cyc.steady.cycles
        total = plan.n_samples + 600
        for k in range(total):
            if jam is not None and k == jam[0]:
                cyc.hw.plant.jam(jam[1], jam[2])
            if freeze is not None and k == freeze[0]:        # (cycle, drive): its encoder freezes
                cyc.hw.plant.add_fault("position_freeze", drive=freeze[1])
            if faults and k in faults:
                cyc.hw.plant.add_fault(**faults[k])
            cyc.step(0.0, overruns.get(k, 0) if overruns else 0)
            rows.append(np.r_[cyc.q, cyc.force, cyc.status.header])   # the status header too
            _take_events(cyc, events)
            moving += cyc.reference.moving
            if st is not None and cyc.cycles % 5 == 0:
                st.step()
        cyc.events.extend(events)             # all of the run's, for the tests that read them
        tel, first, lost = rings[0].read()
        assert lost == 0
        if tr is not None:
            cyc.reference.traj = None
            tr.close()
            st.close()
        return (np.array(rows), np.delete(tel, TIMING, axis=1), cyc,
                cyc.steady.cycles - before, total, moving)
    finally:
        for r in rings:
            r.close()


@pytest.mark.parametrize("controller", ["pd", "l1", "extended_l1", "extended_l1_friction"])
def test_the_steady_path_gives_the_numbers_of_the_phases(controller):
    extra = f"control:\n  controller: {controller}\n"
    fast_rows, fast_tel, fast, steady_cycles, total, moving = _run(extra, True)
    slow_rows, slow_tel, slow, none, _, _ = _run(extra, False)
    assert fast.state == slow.state == "ready", (fast.fault, slow.fault)
    assert none == 0 and moving > 2500
    assert steady_cycles >= total - 5         # all but where a motion starts or ends
    assert np.ptp(fast_rows[:, :6], axis=0).max() > 0.02       # it moved
    np.testing.assert_array_equal(fast_rows, slow_rows)
    assert fast_tel.shape == slow_tel.shape and fast_tel.shape[0] > 3000
    np.testing.assert_array_equal(fast_tel, slow_tel)
    tc = fast.status.views["timing_count"]
    assert tc[0] == slow.status.views["timing_count"][0] == fast.cycles
    for a, b in zip(fast.controller.estimates().values(), slow.controller.estimates().values()):
        np.testing.assert_array_equal(a, b)
    assert fast.steady.context(controller).stale() == []


def test_a_streamed_trajectory_takes_the_steady_path_with_the_same_numbers():
    fast_rows, fast_tel, fast, steady_cycles, total, moving = _run("", True, streamed=True)
    slow_rows, slow_tel, _, _, _, _ = _run("", False, streamed=True)
    assert fast.state == "ready", fast.fault
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)
    blocks = -(-moving // 250)
    assert steady_cycles >= total - 5 - blocks          # and where a block begins


#: overruns during the run (cycle -> deadlines passed): single and double ones mid-move, one on the
#: last samples of the first move, one where a streamed block of 250 samples is crossed
OVERRUNS = {400: 1, 401: 1, 700: 2, 1240: 1, 1499: 3, 1745: 1, 2200: 2}


@pytest.mark.parametrize("streamed", [False, True])
def test_a_cycle_after_an_overrun_takes_the_steady_path_with_the_numbers_of_the_phases(streamed):
    """The reference skips the samples whose time passed and the velocity estimate divides by the
    periods that passed, on the steady path as in the phases: the same q, forces and rows."""
    extra = "safety:\n  overrun_limit: 100\n"
    fast_rows, fast_tel, fast, steady_cycles, total, moving = _run(extra, True, streamed=streamed,
                                                                   overruns=OVERRUNS)
    slow_rows, slow_tel, slow, _, _, _ = _run(extra, False, streamed=streamed, overruns=OVERRUNS)
    assert fast.state == slow.state == "ready", (fast.fault, slow.fault)
    assert fast.overruns == slow.overruns == len(OVERRUNS)
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)
    moving_on_time = _run(extra, True, streamed=streamed)[5]
    assert moving == moving_on_time - sum(OVERRUNS.values())   # the samples whose time passed: skipped
    blocks = -(-moving // 250) if streamed else 0
    # steady but where a motion starts or ends, a block begins, or an overrun crosses into a block
    assert steady_cycles >= total - 5 - 2 * blocks, (steady_cycles, total)


def test_the_overrun_that_is_the_fault_is_found_as_in_the_phases():
    """``overrun_limit`` overruns within the window: the ``overruns`` fault at the same cycle."""
    extra = "safety:\n  overrun_limit: 3\n"
    many = {300: 1, 310: 1, 320: 1, 330: 1}
    fast = _run(extra, True, overruns=many)
    slow = _run(extra, False, overruns=many)
    assert fast[2].fault is not None and fast[2].fault.kind == "overruns"
    assert fast[2].fault.as_dict() == slow[2].fault.as_dict()
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])


#: TPDOs that do not come during the run (cycle -> plant fault): one drive for one SYNC, for three,
#: two drives at once, one where a block of 250 samples is crossed, and drive 5 from cycle 1600 on
#: with probability 0.05 per SYNC
DROPS = {300: dict(kind="tpdo_drop", drive=2, count=1), 600: dict(kind="tpdo_drop", drive=4, count=3),
         900: dict(kind="tpdo_drop", drive=1, count=2), 901: dict(kind="tpdo_drop", drive=6, count=2),
         1248: dict(kind="tpdo_drop", drive=3, count=4),
         1600: dict(kind="tpdo_drop", drive=5, rate=0.05)}


@pytest.mark.parametrize("streamed", [False, True])
def test_a_cycle_with_a_tpdo_missing_takes_the_steady_path_with_the_numbers_of_the_phases(streamed):
    """q bridged along the reference while a TPDO is missing, the drive back in the velocity
    estimate without a step, the missed feedback counted, the consistency test skipped and its
    count held, on the steady path as in the phases (overruns among them): the same numbers."""
    overruns = {601: 1, 1249: 2, 2000: 1}
    fast_rows, fast_tel, fast, steady_cycles, total, moving = _run("", True, streamed=streamed,
                                                                   faults=DROPS, overruns=overruns)
    slow_rows, slow_tel, slow, _, _, _ = _run("", False, streamed=streamed, faults=DROPS,
                                              overruns=overruns)
    assert fast.state == slow.state == "ready", (fast.fault, slow.fault)
    assert fast.missed_feedback == slow.missed_feedback > 1 + 3 + 2 + 2 + 4 + 20
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)
    np.testing.assert_array_equal(fast.safety.residual_cycles, slow.safety.residual_cycles)
    blocks = -(-moving // 250) if streamed else 0
    assert steady_cycles >= total - 5 - 2 * blocks, (steady_cycles, total)


def test_the_tpdo_missing_that_is_the_fault_is_found_as_in_the_phases():
    """``feedback_missing_cycles`` SYNCs in a row unanswered: the fault at the same cycle."""
    drops = {500: dict(kind="tpdo_drop", drive=4, count=5)}
    fast = _run("", True, faults=drops)
    slow = _run("", False, faults=drops)
    assert fast[2].fault is not None and fast[2].fault.kind == "feedback_missing"
    assert fast[2].fault.as_dict() == slow[2].fault.as_dict()
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])


def test_a_fault_found_on_the_steady_path_is_the_phases_fault():
    """A carriage jammed mid-move: the following error, at the same cycle, with the same words."""
    fast = _run("", True, jam=(800, 2, 900.0))[2]
    slow = _run("", False, jam=(800, 2, 900.0))[2]
    assert fast.fault is not None and fast.fault.kind == "following_error"
    assert fast.fault.as_dict() == slow.fault.as_dict()
    assert fast.events and [e for e in fast.events if e.topic == "fault"][0].payload == \
        [e for e in slow.events if e.topic == "fault"][0].payload


def test_an_inconsistent_encoder_found_on_the_steady_path_is_the_phases_fault():
    """Drive 3's encoder frozen mid-move: encoder_inconsistent naming drive 3 (the steady kernel's
    consistency check on the sample's R), at the same cycle, with the same words and values."""
    fast = _run("", True, freeze=(800, 3))[2]
    slow = _run("", False, freeze=(800, 3))[2]
    assert fast.fault is not None and (fast.fault.kind, fast.fault.drive) == ("encoder_inconsistent", 3)
    assert fast.fault.as_dict() == slow.fault.as_dict()
    assert [e for e in fast.events if e.topic == "fault"][0].payload == \
        [e for e in slow.events if e.topic == "fault"][0].payload


def test_a_bridged_cycle_holds_the_count_of_inconsistent_readings_as_the_phases_do():
    """Drive 3's encoder frozen, 40 inconsistent readings in a row the fault, and drive 1's TPDO
    missing every 7th cycle meanwhile: the bridged cycles make no consistency test and hold the
    count, so the fault comes at the same cycle with the same words."""
    extra = "safety:\n  encoder_residual_cycles: 40\n"
    drops = {k: dict(kind="tpdo_drop", drive=1, count=1) for k in range(805, 1000, 7)}
    fast = _run(extra, True, freeze=(800, 3), faults=drops)
    slow = _run(extra, False, freeze=(800, 3), faults=drops)
    assert fast[2].fault is not None and (fast[2].fault.kind, fast[2].fault.drive) == ("encoder_inconsistent", 3)
    assert fast[2].fault.as_dict() == slow[2].fault.as_dict()
    assert fast[2].missed_feedback == slow[2].missed_feedback >= 5
    np.testing.assert_array_equal(fast[0], slow[0])


def test_a_sample_torn_while_copied_is_a_reference_underrun():
    """The ring slot rewritten between the cycle's check and its copy: the steady kernel finds the
    tag changed after the copy, the cycle faults reference_underrun naming the sample."""
    rings: list = []
    cyc, plant = _cycle("", True, rings)
    try:
        enable_and_hold(cyc, plant)
        plan = moves_plan(cyc.pose.copy(), [Move(TARGET, 0.3)], cyc.dt)
        st = TrajectoryStreamer(cyc.model, plan, _limits(cyc), block_samples=250, slots=3,
                                start_budget_s=0.0, ahead_margin=1.0)
        st.prepare()
        tr = RingTrajectory.attach(st.ring.descriptor())
        cyc.submit("run", trajectory=tr)
        for _ in range(100):
            cyc.step()
        assert cyc.state == "running" and cyc.steady.cycles > 90
        sample = cyc.steady.sample
        torn = {}

        def sample_then_rewrite(ref, periods=1):
            ok = sample(ref, periods)
            if ok and ref.mode == "trajectory":
                torn.update(k=ref.k, tag=int(tr.tags[0]))
                st.ring.tags[0] = -1           # the producer takes the slot after the check
            return ok
        cyc.steady.sample = sample_then_rewrite
        cyc.step()
        assert cyc.state == "fault" and cyc.fault.kind == "reference_underrun", cyc.fault
        assert cyc.fault.values == {"sample": torn["k"], "block": 0}
        # the path to stop along is gone with the slot: the drives' quick stop, no reference
        assert cyc.hw.request == "quick_stop" and cyc.reference.mode == "none"
        for _ in range(20):
            cyc.step()
            assert not cyc.force.any()
        cyc.steady.sample = sample
        st.ring.tags[0] = torn["tag"]
        cyc.reference.traj = None
        tr.close()
        st.close()
    finally:
        for r in rings:
            r.close()


#: a quicker homing than the shipped one (search 20 mm/s instead of 5, latch 2 mm/s instead of 0.4, a
#: shorter move to X0):
#: every phase still runs, in some 6600 cycles instead of 23000


def _home(extra: str, steady: bool, *, stop_at: int | None = None, limit: int = 60000,
          overruns: dict | None = None, faults: dict | None = None, modes: list | None = None):
    """Homing from power-up: (q and force per cycle, telemetry rows, the cycle, steady cycles).
    An adaptive controller's Theta_hat is set to a known value first (the rows show it).
    ``overruns``: {cycle: deadlines the cycle before it ran past}; ``faults``: {cycle: the plant
    fault's keywords}; ``modes``: filled with each cycle's (reference mode, all TPDOs in)."""
    rings: list = []
    cyc, plant = _cycle(extra, steady, rings)
    try:
        theta = getattr(cyc.controller, "Theta_hat_u", None)
        if theta is not None:
            theta[:] = np.arange(1.0, theta.size + 1) * 1e-3       # in place: the kernels hold it
        cyc.submit("home")
        rows, events = [], []
        for k in range(limit):
            if k == stop_at:
                cyc.submit("stop")
            if faults and k in faults:
                cyc.hw.plant.add_fault(**faults[k])
            cyc.step(0.0, overruns.get(k, 0) if overruns else 0)
            rows.append(np.r_[cyc.q, cyc.force, cyc.status.header])   # the status header too
            _take_events(cyc, events)
            if modes is not None:
                modes.append((cyc.reference.mode, bool(cyc.fb.all_fresh)))
            if k > 10 and cyc.state in ("ready", "fault", "disabled"):
                break
        cyc.events.extend(events)             # all of the run's, for the tests that read them
        tel, first, lost = rings[0].read()
        assert lost == 0
        return (np.array(rows), np.delete(tel, TIMING, axis=1), cyc,
                cyc.steady.cycles)
    finally:
        for r in rings:
            r.close()


@pytest.mark.parametrize("controller", ["pd", "extended_l1"])
def test_homing_takes_the_steady_path_with_the_numbers_of_the_phases(controller):
    """Every homing cycle but the few where a phase changes state (the homing's own end, the move to
    X0's start) is steady, the cycles after an overrun and with a TPDO missing or back too (q
    bridged along last cycle's reference, copied before homing's step); q, forces, telemetry (the configured
    controller's estimates shown in the rows while the homing controller commands) and the offsets
    are the phases' bit for bit."""
    extra = f"control:\n  controller: {controller}\n{QUICK_HOMING}"
    overruns = {k: 1 + k % 3 for k in range(500, 5000, 450)}
    drops = {k: dict(kind="tpdo_drop", drive=1 + k % 6, count=2) for k in range(700, 5000, 900)}
    fast_rows, fast_tel, fast, steady_cycles = _home(extra, True, overruns=overruns, faults=drops)
    slow_rows, slow_tel, slow, none = _home(extra, False, overruns=overruns, faults=drops)
    assert fast.missed_feedback == slow.missed_feedback == 2 * len(drops)
    assert fast.overruns == slow.overruns == len(overruns)
    assert fast.state == slow.state == "ready", (fast.fault, slow.fault)
    assert fast.homed and none == 0
    n = len(fast_rows)
    assert n > 5000
    assert n - steady_cycles < 3 * len(drops), (steady_cycles, n)   # each drop: 2 missing, 1 back
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)
    np.testing.assert_array_equal(fast.offsets, slow.offsets)
    est = LAYOUT.groups["est"]
    if controller == "extended_l1":            # the rows show the configured controller's Theta_hat
        m = fast.controller.Theta_hat_u.size
        np.testing.assert_allclose(fast_tel[100, est][:m], np.arange(1.0, m + 1) * 1e-3 * fast.controller.unit_n)
    assert fast.steady.homing_context(controller).stale() == []


def test_homing_ending_in_a_cycle_with_a_tpdo_missing_is_the_phases():
    """The cycle where homing ends with a TPDO missing (the steady path took homing's step, then
    hands the cycle to the phases), the one before it bridged too (on the steady path): q bridged
    along the homing's reference of the cycle before, as the phases bridge it, bit for bit."""
    from arrowd.states import ReferenceMode

    modes: list = []
    _home(QUICK_HOMING, True, modes=modes)
    homing = ReferenceMode.HOMING
    end = next(k for k in range(1, len(modes)) if modes[k - 1][0] is homing and modes[k][0] is not homing)
    faults = {end - 1: dict(kind="tpdo_drop", drive=2, count=2)}
    modes = []
    fast_rows, fast_tel, fast, _ = _home(QUICK_HOMING, True, faults=faults, modes=modes)
    slow_rows, slow_tel, slow, _ = _home(QUICK_HOMING, False, faults=faults)
    assert modes[end - 1][0] is homing and modes[end][0] is not homing
    assert not modes[end - 1][1] and not modes[end][1]    # both cycles have the TPDO missing
    assert fast.missed_feedback == slow.missed_feedback == 2
    assert fast.state == slow.state == "ready", (fast.fault, slow.fault)
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)


def test_a_failing_homing_and_a_stop_during_homing_on_the_steady_path_are_the_phases():
    """A switch out of reach: homing_failed naming axis 4 at the same cycle; a stop mid-search:
    the homing decelerates, waits for the carriages at rest, the drives go off, at the same cycle."""
    fail = QUICK_HOMING + "  max_travel_m: 0.012\nplant:\n  faults:\n    - {at: 0, drive: 4, kind: home_switch_dead}\n"
    fast_rows, _, fast, _ = _home(fail, True)
    slow_rows, _, slow, _ = _home(fail, False)
    assert fast.fault is not None and (fast.fault.kind, fast.fault.drive) == ("homing_failed", 4)
    assert fast.fault.as_dict() == slow.fault.as_dict()
    np.testing.assert_array_equal(fast_rows, slow_rows)
    fast_rows, fast_tel, fast, steady_cycles = _home(QUICK_HOMING, True, stop_at=3000)
    slow_rows, slow_tel, slow, _ = _home(QUICK_HOMING, False, stop_at=3000)
    assert fast.state == slow.state == "disabled" and not fast.homed
    assert steady_cycles > 2500
    np.testing.assert_array_equal(fast_rows, slow_rows)
    np.testing.assert_array_equal(fast_tel, slow_tel)


@pytest.mark.parametrize("steady", [True, False], ids=["steady", "phases"])
@pytest.mark.parametrize("controller", ["pd", "extended_l1"])
def test_the_row_and_header_kernels_write_the_numpy_oracles_row_and_header(controller, steady):
    """Enable, hold, a move there and back: after every cycle the telemetry row the kernel wrote
    is the oracle's (tests/oracles/publish.py) bit for bit but its timing, and the status header
    is the oracle's where it was due (every ``status_every`` cycles, and in a cycle with an event)
    and else untouched but its timing count."""
    from oracles import publish as oracle

    rings: list = []
    cyc, plant = _cycle(f"control:\n  controller: {controller}\n", steady, rings)
    try:
        tel = rings[0]
        timing = [LAYOUT.column("compute_us"), LAYOUT.column("latency_us")]
        tc = LAYOUT_HEADER["timing_count"][0]

        def step_and_compare():
            before = cyc.status.header.copy()
            cyc.events.clear()                  # taken between cycles, as the cycle process does
            cyc.step()
            got = tel.data[(tel.write_count - 1) % tel.capacity].copy()
            got[timing] = np.nan
            np.testing.assert_array_equal(got, oracle.row(cyc))
            h = cyc.status.header
            if not cyc.cycles % cyc.publisher.status_every or cyc.events:
                np.testing.assert_array_equal(h, oracle.header(cyc, before))
                return 1
            expected = before.copy()
            expected[tc] += 1
            np.testing.assert_array_equal(h, expected)
            return 0

        headers = 0
        assume_homed(cyc, plant)
        cyc.submit("enable")
        for _ in range(300):
            headers += step_and_compare()
        assert cyc.state == "ready"
        plan = moves_plan(cyc.pose.copy(), [Move(TARGET, 0.2), Move(tuple(cyc.pose), 0.2)], cyc.dt)
        cyc.submit("run", trajectory=joint_block(cyc.model, plan, 0, plan.n_samples))
        for _ in range(plan.n_samples + 100):
            headers += step_and_compare()
        assert cyc.state == "ready" and headers > 40
        assert (cyc.steady.cycles > plan.n_samples - 10) is steady
        if controller == "extended_l1":
            assert np.any(cyc.controller.Theta_hat_u != 0)      # the row shows moving estimates
    finally:
        for r in rings:
            r.close()
