"""Trajectories in blocks: plans evaluated by range, the ring of blocks between supervisor and cycle,
the start check and the ahead-check (arrowd.trajectory.plan, .ring, .stream),
and the cycle following a streamed trajectory on the soft plant."""

import threading
from dataclasses import fields

import numpy as np
import pytest

from arrowd.config import load_config, load_model
from arrowd.errors import TrajectoryError
from arrowd.homing import CoordinatedHoming
from arrowd.loop.reference import Advance, Reference
from arrowd.model import RobotModel
from arrowd.trajectory import Move, files, parse, reference_trajectory
from arrowd.trajectory.check import check_limits
from arrowd.trajectory.plan import (
    MovesPlan,
    block_ranges,
    joint_block,
    moves_plan,
    n_blocks,
    samples_plan,
)
from arrowd.trajectory.ring import (
    PRIVATE_NAMES,
    RING_NAMES,
    ReferenceUnderrun,
    RingTrajectory,
    TrajectoryRing,
)
from arrowd.trajectory.stream import TrajectoryStreamer

from conftest import ROOT
from oracles import rail_arms as oracle

DT = 2e-4
NAMES = [f.name for f in fields(__import__("arrowd.trajectory", fromlist=["JointTrajectory"]).JointTrajectory)][1:]


class WithoutKernel:
    """The model as a layout defined by its kinematics alone sees it: ``RobotModel``'s default
    ``trajectory_terms`` (numpy, from the kinematics) and ``first_violation`` (pose by pose)."""

    def __init__(self, model):
        self._model = model

    def __getattr__(self, name):
        return getattr(self._model, name)

    def trajectory_terms(self, *args, **kwargs):
        return RobotModel.trajectory_terms(self, *args, **kwargs)

    def first_violation(self, Xs):
        return RobotModel.first_violation(self, Xs)


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(ROOT / "config" / "sim.yaml")
    return cfg, load_model(cfg)


def reference_plan():
    X0, moves, rests = reference_trajectory()
    return MovesPlan(X0, moves, DT, **rests)


def test_blocks_of_a_plan_are_the_whole_trajectory_exactly(setup):
    cfg, model = setup
    samples = files.load_trajectory(ROOT / "examples" / "short.csv")
    start = np.asarray(samples.X[0]) + np.array([0.01, 0.0, 0.0, 0.0])
    for plan in (reference_plan(), samples_plan(samples, DT, start, 0.3)):
        whole = joint_block(model, plan, 0, plan.n_samples)
        B = 1777                                  # blocks that end anywhere, not on a move boundary
        seen = 0
        for b, k0, k1 in block_ranges(plan.n_samples, B):
            blk = joint_block(model, plan, k0, k1)
            assert k0 == b * B and len(blk) == k1 - k0
            for name in NAMES:
                np.testing.assert_array_equal(getattr(blk, name), getattr(whole, name)[k0:k1], err_msg=name)
            seen = k1
        assert seen == plan.n_samples
        assert b + 1 == n_blocks(plan.n_samples, B)
        np.testing.assert_array_equal(plan.final_pose, whole.X[-1])


def test_a_refusal_in_a_block_names_the_sample_of_the_whole_trajectory(setup):
    cfg, model = setup
    X0 = np.array(model.home_pose)
    plan = MovesPlan(X0, [Move((0.0, 0.0, -0.30, 0.0), 0.5), Move((0.0, 0.0, -0.45, 0.0), 0.5)], DT,
                     rest_before_s=0.0, rest_between_s=0.0, rest_after_s=0.0)
    with pytest.raises(TrajectoryError) as whole:
        joint_block(model, plan, 0, plan.n_samples)
    k_bad = int(str(whole.value).split()[1])
    assert k_bad > 2500                            # in the second move
    with pytest.raises(TrajectoryError) as part:
        joint_block(model, plan, 2000, plan.n_samples)
    assert str(part.value) == str(whole.value)


def fill(ring, model, plan, blocks):
    """Blocks written as the streamer writes them: in place in the slot (row 1 on), then published."""
    for b in blocks:
        _, k0, k1 = list(block_ranges(plan.n_samples, ring.B))[b]
        slot = ring.begin(b)
        joint_block(model, plan, k0, k1, out={name: a[1:] for name, a in slot.items()})
        ring.publish(b)


def test_ring_hands_every_sample_over_and_refuses_a_missing_block(setup):
    cfg, model = setup
    plan = MovesPlan(model.home_pose, [Move((0.05, 0.01, -0.29, 0.05), 0.3)], DT,
                     rest_before_s=0.0, rest_after_s=0.0)
    whole = joint_block(model, plan, 0, plan.n_samples)
    ring = TrajectoryRing.create(plan.n_samples, 6, DT, plan.final_pose, 400, 3)
    try:
        cyc = RingTrajectory.attach(ring.descriptor())
        assert len(cyc) == plan.n_samples and ring.S == 3
        nb = n_blocks(plan.n_samples, 400)
        fill(ring, model, plan, [0, 1])
        assert not ring.free(3)                   # slot of block 0, which the cycle has not left
        blk, j, late = cyc.locate(0)
        assert not late and j == 0
        np.testing.assert_array_equal(blk.q[j], whole.q[0])
        with pytest.raises(ReferenceUnderrun):
            cyc.locate(2 * 400)                   # block 2 not written
        fill(ring, model, plan, [2])
        for k in range(0, plan.n_samples):
            b = min(k // 400, nb - 1)
            if b >= 3 and not ring.ready(b):
                assert ring.free(b)               # the cycle left block b - 3
                fill(ring, model, plan, [b])
            blk, j, late = cyc.locate(k)
            assert not late or b + 1 < nb
            for name in ("q", "qdot", "Y", "R", "X", "Ya"):
                np.testing.assert_array_equal(getattr(blk, name)[j], getattr(whole, name)[k])
            cyc.check(k)
            if k + 1 < plan.n_samples and j + 1 <= 400:
                np.testing.assert_array_equal(blk.q[j + 1], whole.q[k + 1])   # the neighbour too
        np.testing.assert_array_equal(cyc.final_pose, whole.X[-1])
        cyc.close()
    finally:
        ring.close()


def test_entering_a_block_whose_successor_is_missing_is_late(setup):
    cfg, model = setup
    plan = MovesPlan(model.home_pose, [Move((0.05, 0.0, -0.30, 0.0), 0.3)], DT, rest_before_s=0.0,
                     rest_after_s=0.0)
    ring = TrajectoryRing.create(plan.n_samples, 6, DT, plan.final_pose, 300, 3)
    try:
        cyc = RingTrajectory.attach(ring.descriptor())
        fill(ring, model, plan, [0, 1])
        assert cyc.locate(299)[2] is False        # block 0; block 1 is there
        blk, j, late = cyc.locate(300)            # enters block 1, block 2 missing
        assert late and j == 0
        assert cyc.available_end(300) == 601      # the stop's horizon: the end of block 1
        cyc.close()
    finally:
        ring.close()


def limits(model, cfg):
    return lambda blk, k0, before, after: check_limits(model, blk, cfg.safety, cfg.control.force_limit_n, k0,
                                                       hold_before=before, hold_after=after)


class SteppedClock:
    """A clock that advances ``per_call`` s each time it is read."""

    def __init__(self, per_call: float):
        self.t = 0.0
        self.per_call = per_call

    def __call__(self) -> float:
        self.t += self.per_call
        return self.t


def long_plan(model, seconds: float):
    X0 = np.array(model.home_pose)
    moves = [Move((0.1 * (-1) ** i, 0.02, -0.30, 0.0), 1.0) for i in range(int(seconds / 1.25))]
    return moves_plan(X0, moves, DT)


def test_start_check_goes_ahead_only_when_a_slower_check_still_gains(setup):
    cfg, model = setup
    plan = long_plan(model, 40.0)
    # each block (1000 samples = 0.2 s of motion) checked in 0.01 s of this clock: 20 x real time
    fast = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=4,
                              start_budget_s=0.05, ahead_margin=4.0, clock=SteppedClock(0.005))
    slow = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=4,
                              start_budget_s=0.05, ahead_margin=4.0, clock=SteppedClock(0.2))
    try:
        r = fast.prepare()
        assert r.ahead and r.checked < plan.n_samples and fast.next_ring_block == 4
        assert r.rate_x_real_time > 4.0
        r = slow.prepare()                      # 2 x real time: a 4 x slower check would fall behind
        assert not r.ahead and r.checked == plan.n_samples
        assert slow.checked_blocks == n_blocks(plan.n_samples, 1000) and slow.next_ring_block == 4
    finally:
        fast.close()
        slow.close()


def test_start_check_ends_early_only_when_its_outcome_is_certain(setup):
    cfg, model = setup
    plan = long_plan(model, 40.0)                         # 200 blocks of 1000 samples
    nb = n_blocks(plan.n_samples, 1000)
    # 0.005 s of this clock per block (40 x real time): the whole check takes 1 s
    early = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=4,
                               start_budget_s=0.25, ahead_margin=4.0, clock=SteppedClock(0.005))
    whole = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=4,
                               start_budget_s=1.2, ahead_margin=4.0, clock=SteppedClock(0.005))
    try:
        r = early.prepare()
        # the clock is read once per block from the ring's 4th on: a fifth of the budget (0.05 s)
        # is 13 blocks in (14 with the clock's rounding), 0.93 s of check left, over twice the
        # 0.2 s of budget left, and the check gains on the robot by the margin: the start goes
        # on, the rest checked ahead (with the whole budget waited out: 53 blocks)
        assert r.ahead and 13 <= early.checked_blocks <= 14 and early.next_ring_block == 4
        assert r.check_s <= 0.065
        # a budget of 1.2 s holds the whole check (1 s): it is never cut short
        r = whole.prepare()
        assert not r.ahead and r.checked == plan.n_samples and whole.checked_blocks == nb
    finally:
        early.close()
        whole.close()


def test_a_refusal_found_ahead_never_reaches_the_ring(setup):
    cfg, model = setup
    X0 = np.array(model.home_pose)
    moves = [Move((0.1 * (-1) ** i, 0.0, -0.30, 0.0), 1.0) for i in range(8)]
    moves.append(Move((0.3, 0.0, -0.30, 0.0), 0.05))        # far too fast: speed and force limits
    plan = moves_plan(X0, moves, DT)
    st = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=3,
                            start_budget_s=0.01, ahead_margin=1.0, clock=SteppedClock(0.001))
    try:
        r = st.prepare()
        assert r.ahead
        refused = []
        stop = threading.Event()
        st.run(stop, refused.append, poll_s=0.001)            # the cycle never moves: ring stays full
        assert len(refused) == 1 and "above the limit" in str(refused[0])
        k_bad = int(str(refused[0]).split()[1])
        b_bad = k_bad // 1000
        assert st.checked_blocks == b_bad
        assert all(int(t) < b_bad for t in st.ring.tags)
    finally:
        st.close()


def test_the_whole_check_refuses_before_anything_moves(setup):
    cfg, model = setup
    X0 = np.array(model.home_pose)
    plan = moves_plan(X0, [Move((0.1, 0.0, -0.30, 0.0), 1.0), Move((0.3, 0.0, -0.30, 0.0), 0.05)], DT)
    st = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=1000, slots=4,
                            start_budget_s=10.0, ahead_margin=4.0)
    try:
        with pytest.raises(TrajectoryError, match="above the limit"):
            st.prepare()
    finally:
        st.close()


def reference_of(cfg, model):
    homing = CoordinatedHoming(cfg.homing, cfg.robot.home_switch_m, DT)
    return Reference(model, homing, DT, cfg.safety.stop_decel_m_s2)


def test_reference_follows_a_ring_as_the_whole_trajectory_and_stops_on_a_late_block(setup):
    cfg, model = setup
    plan = MovesPlan(model.home_pose, [Move((0.08, 0.02, -0.28, 0.05), 0.6)], DT, rest_before_s=0.0,
                     rest_after_s=0.0)
    whole = joint_block(model, plan, 0, plan.n_samples)
    ring = TrajectoryRing.create(plan.n_samples, 6, DT, plan.final_pose, 500, 3)
    try:
        tr = RingTrajectory.attach(ring.descriptor())
        fill(ring, model, plan, [0, 1, 2])
        a, b = reference_of(cfg, model), reference_of(cfg, model)
        a.start_trajectory(whole)
        b.start_trajectory(tr)
        q0, sw = np.zeros(6), np.zeros(6, dtype=bool)
        for k in range(1300):
            assert a.advance(q0, sw) is Advance.NOTHING
            what = b.advance(q0, sw)
            if what is Advance.REFERENCE_LATE:
                break
            for name in ("q_d", "qdot_d", "qddot_d", "Y_d", "R", "X_d"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{name} at {k}")
        # blocks 0..2 hold samples 0..1500; entering block 2 at sample 1000 needs block 3: late
        assert what is Advance.REFERENCE_LATE and b.k == 1001
        b.stop()                                       # the controlled stop on what the ring has
        v0 = np.max(np.abs(b.qdot_d))
        for _ in range(20000):
            if b.advance(q0, sw) is Advance.TRAJECTORY_DONE:
                break
            assert b.k <= 1501
        else:
            raise AssertionError("the stop did not end")
        assert v0 > 0.05 and b.mode == "hold" and np.all(b.qdot_d == 0.0)
        b.traj = None
        tr.close()
    finally:
        ring.close()


# ------------------------------------------------------------------ the cycle on the soft plant
def test_cycle_follows_a_streamed_trajectory_as_the_whole_one_and_stops_on_an_underrun():
    """The same moves, prepared whole and streamed through a 3-slot ring of 0.05 s blocks (the
    producer stepped between cycles), give the same commanded forces cycle for cycle; a producer
    that stops makes the cycle fault reference_underrun and stop along the path, at rest after."""
    from cyclehelp import assert_no_further_motion, enable_and_hold, plant_cycle


    runs = {}
    for mode in ("whole", "streamed", "starved"):
        cyc, plant, hw = plant_cycle(seed=3)
        enable_and_hold(cyc, plant)
        cfg, model = cyc.cfg, cyc.model
        target = [0.04, 0.01, -0.29, 0.03]
        plan = moves_plan(cyc.pose.copy(), [Move(tuple(target), 0.4)], cyc.dt)
        forces = []
        if mode == "whole":
            cyc.submit("run", trajectory=joint_block(model, plan, 0, plan.n_samples))
            step_producer = lambda: None  # noqa: E731
        else:
            st = TrajectoryStreamer(model, plan, limits(model, cfg), block_samples=250, slots=3,
                                    start_budget_s=0.0, ahead_margin=1.0)
            st.prepare()
            tr = RingTrajectory.attach(st.ring.descriptor())
            cyc.submit("run", trajectory=tr)
            stop_after = 5 if mode == "starved" else 10 ** 9
            step_producer = lambda st=st, stop_after=stop_after: (  # noqa: E731
                st.next_ring_block < stop_after and st.step())
        for _ in range(plan.n_samples + 400):
            cyc.step()
            forces.append(cyc.force.copy())
            if cyc.cycles % 5 == 0:
                step_producer()
            if cyc.state in ("ready", "fault") and cyc.reference.mode == "hold":
                break
        runs[mode] = (np.array(forces), cyc.state, cyc.fault)
        if mode == "starved":
            assert cyc.state == "fault" and cyc.fault.kind == "reference_underrun", cyc.fault
            assert cyc.fault.values["block"] == 5
            assert_no_further_motion(cyc, plant)
        else:
            assert cyc.state == "ready", cyc.fault
        if mode != "whole":
            cyc.reference.traj = None
            tr.close()
            st.close()
    whole, streamed = runs["whole"][0], runs["streamed"][0]
    assert whole.shape == streamed.shape
    np.testing.assert_array_equal(whole, streamed)
    starved = runs["starved"][0]
    k_fault = 4 * 250             # entering block 4 with block 5 missing
    np.testing.assert_array_equal(starved[:k_fault], whole[:k_fault])


def test_a_block_shorter_than_the_longest_stop_is_refused_at_load():
    from arrowd.errors import ConfigError

    from cyclehelp import sim_config

    with pytest.raises(ConfigError, match=r"trajectory\.block_s: 0\.2 s is shorter than .* 0\.469 s"):
        sim_config("trajectory:\n  block_s: 0.2")
    cfg = sim_config("trajectory:\n  block_s: 0.5")
    assert cfg.trajectory.block_samples(cfg.loop.period_s) == 2500
    # without block_s: the longest stop's path rounded up to 0.1 s (0.469 -> 0.5; 3 m/s: 0.703 -> 0.8)
    assert sim_config("").trajectory.block_s == 0.5
    assert sim_config("safety:\n  max_joint_speed_m_s: 3.0").trajectory.block_s == 0.8
    assert sim_config("safety:\n  max_joint_speed_m_s: 3.2\n  stop_decel_m_s2: 7.5").trajectory.block_s == 0.4


def test_trajectory_files_are_read_within_a_size_limit(tmp_path):
    import os

    zero = tmp_path / "zero.csv"
    os.symlink("/dev/zero", zero)
    with pytest.raises(parse.TrajectoryFileError, match=r"zero\.csv: more than 1 MiB .* not read further"):
        files.load_trajectory(zero, max_bytes=2 ** 20)
    # with the default limit /dev/zero is one line without an end: refused past 1 MiB of it
    with pytest.raises(parse.TrajectoryFileError, match=r"zero\.csv:1: a line longer than 1 MiB"):
        files.load_trajectory(zero)
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:
        f.truncate(3 * 2 ** 30)                        # 3 GiB, sparse: refused by its size, unread
    with pytest.raises(parse.TrajectoryFileError, match=r"big\.csv: 3072 MiB is larger than the limit .* 256 MiB"):
        files.load_trajectory(big)
    small = tmp_path / "ok.csv"
    small.write_text("t,x,y,z,theta\n0,0,0,-0.3,0\n0.5,0.01,0,-0.3,0\n")
    assert len(files.load_trajectory(small, max_bytes=small.stat().st_size)) == 2
    with pytest.raises(parse.TrajectoryFileError, match="larger than the limit"):
        files.load_trajectory(small, max_bytes=small.stat().st_size - 1)


def test_compiled_trajectory_terms_equal_the_numpy_reference(setup):
    cfg, model = setup
    plan = reference_plan()
    t, X, Xd, Xdd = plan.cartesian(0, plan.n_samples)
    first, limit, compiled = model.trajectory_terms(X, Xd, Xdd)
    assert first == -1 and limit is None
    # the regressor alone (the other terms in scratch rows of stride 0): the same Y, bit for bit
    first_y, _, only = model.trajectory_terms(X, Xd, Xdd, regressor_only=True)
    assert first_y == -1 and only[3].strides[0] == 0
    np.testing.assert_array_equal(only[4], compiled[4])
    # the oracle's terms, each by its own definition, and the default of a layout defined by its
    # kinematics alone (RobotModel's, numpy)
    _, _, generic = WithoutKernel(model).trajectory_terms(X, Xd, Xdd)
    for name, a, b, c in zip("q qdot qddot Jm Y R Yg Ya".split(), compiled,
                             oracle.trajectory_terms(model, X, Xd, Xdd), generic):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.max(np.abs(b)), err_msg=name)
        np.testing.assert_allclose(c, b, rtol=0, atol=1e-12 * np.max(np.abs(b)), err_msg=name)
    # every workspace limit flags the same first sample with the same sentence, and q on a grid
    # of poses across and beyond the box agrees where the pose is reachable
    rng = np.random.default_rng(5)
    lo, hi = model.box_low, model.box_high
    Xs = rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), size=(4000, 4))
    zeros = np.zeros_like(Xs)
    for k in range(0, 4000, 97):
        one = Xs[k:k + 1]
        first, limit, _ = model.trajectory_terms(one, zeros[:1], zeros[:1])
        expected = oracle.first_violation(model, one)
        assert (first == 0) == (expected is not None), one
        assert model.first_violation(one) == expected
        assert limit == (expected[1] if expected else None)
    assert model.first_violation(Xs) == oracle.first_violation(model, Xs)
    first, _, terms = model.trajectory_terms(Xs, zeros, zeros)
    reachable = np.isfinite(terms[0]).all(axis=1)
    assert reachable.sum() > 100
    np.testing.assert_allclose(terms[0][reachable], model.inverse_kinematics(Xs[reachable]), rtol=0,
                               atol=1e-12)
    good = np.tile(model.home_pose, (3, 1)) + np.array([[0, 0, 0, 0], [0.05, 0.01, 0.02, 0.1], [0.0, 0.0, 0.0, 0.0]])
    good[2] = [0.5, 0, -0.3, 0]                                 # outside the box in x
    for layout in (WithoutKernel(model), model):
        with pytest.raises(TrajectoryError) as exc:
            from arrowd.trajectory import joint_trajectory

            joint_trajectory(layout, np.arange(3) * DT, good, np.zeros((3, 4)), np.zeros((3, 4)), DT,
                             first_sample=40)
        assert str(exc.value).startswith("sample 42 (t = 0.0004 s) breaks the box.x limit: pose x = 0.5 m")


def test_uploads_join_checked_chunks_within_their_bounds():
    from arrowd.trajectory.uploads import UploadError, Uploads

    clock = SteppedClock(0.0)
    up = Uploads(max_samples=25, max_open=2, idle_s=10.0, clock=clock)
    params = {"t": [0.01 * k for k in range(20)], "x": [0.0] * 20, "y": [0.0] * 20, "z": [-0.3] * 20,
              "theta": [0.0] * 20}
    chunks = parse.chunk_params(params, 8)
    assert [len(c["t"]) for c in chunks] == [8, 8, 4]
    token = None
    for c in chunks:
        token, n = up.append(token, parse.params_to_columns(c))
    assert n == 20 and up.count(token) == 20
    cols = up.take(token)
    np.testing.assert_array_equal(cols["t"], params["t"])
    samples = parse.columns_to_samples(cols)
    assert len(samples) == 20 and samples.Xdot.shape == (20, 4)
    with pytest.raises(UploadError, match="no open upload"):
        up.take(token)                                          # used
    a, _ = up.append(None, parse.params_to_columns(chunks[0]))
    with pytest.raises(UploadError, match="columns"):
        up.append(a, parse.params_to_columns(dict(chunks[1], vx=[0.0] * 8, vy=[0.0] * 8, vz=[0.0] * 8,
                                                                 vtheta=[0.0] * 8)))
    up.append(None, parse.params_to_columns(chunks[0]))
    with pytest.raises(UploadError, match="2 uploads are open"):
        up.append(None, parse.params_to_columns(chunks[0]))
    assert up.append(a, parse.params_to_columns(chunks[1]))[1] == 16
    assert up.append(a, parse.params_to_columns(chunks[2]))[1] == 20
    with pytest.raises(UploadError, match="more than 25 samples"):
        up.append(a, parse.params_to_columns(chunks[1]))    # 28: refused, and the upload dropped
    with pytest.raises(UploadError, match="no open upload"):
        up.take(a)
    b, _ = up.append(None, parse.params_to_columns(chunks[0]))
    clock.t += 11.0                                             # idle: dropped
    with pytest.raises(UploadError, match="no open upload"):
        up.take(b)
    with pytest.raises(parse.TrajectoryFileError, match=r"samples.x\[13\]: not a number"):
        parse.params_to_columns(dict(chunks[1], x=[0.0] * 5 + ["a"] + [0.0] * 2), first=8)


def test_the_sampled_reference_check_is_the_same_compiled(setup):
    from arrowd.trajectory.check import sampled_reference

    cfg, model = setup
    plan = reference_plan()
    blk = joint_block(model, plan, 20000, 26000)
    for before, after in ((True, True), (False, False), (False, True)):
        a = sampled_reference(WithoutKernel(model), blk, before, after)
        b = sampled_reference(model, blk, before, after)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_allclose(b[2], a[2], rtol=0, atol=1e-12 * np.max(np.abs(a[2])))


def test_the_condition_by_jacobi_rotations_is_numpy_s():
    from arrowd.model.kernels import symmetric_eigenvalue_range

    rng = np.random.default_rng(2)
    W = np.empty((4, 4))
    for _ in range(200):
        J = rng.normal(size=(6, 4)) * rng.uniform(0.01, 10.0, size=4)
        A = J.T @ J
        lo, hi = symmetric_eigenvalue_range(A, W)
        ev = np.linalg.eigvalsh(A)
        assert lo == pytest.approx(ev[0], rel=1e-10) and hi == pytest.approx(ev[-1], rel=1e-12)


def test_the_compiled_condition_check_is_numpy_s_on_both_sides_of_the_limit(setup):
    """The kernel skips the Jacobi rotations where trace(A) trace(A^-1) (a bound of cond^2) is within
    the limit; with the limit set at the median condition of poses spread over the box, about half
    are refused, some within 1 % of the limit, each exactly as numpy's cond(J_m) decides."""
    import copy

    cfg, model = setup
    rng = np.random.default_rng(11)
    lo, hi = model.box_low, model.box_high
    X = rng.uniform(lo, hi, size=(3000, 4))
    zeros = np.zeros((1, 4))
    reachable = [x for x in X if oracle.first_violation(model, x[None]) is None]
    assert len(reachable) > 1000
    Xr = np.array(reachable)
    first, _, terms = model.trajectory_terms(Xr, np.zeros_like(Xr), np.zeros_like(Xr))
    cond = np.linalg.cond(terms[3])
    m = copy.copy(model)
    m.max_condition = float(np.median(cond))
    near = np.abs(cond / m.max_condition - 1.0) < 0.01
    assert near.sum() > 20
    refused = 0
    for x, c in zip(Xr, cond):
        f, _, _ = m.trajectory_terms(x[None], zeros, zeros)
        numpy_says = oracle.first_violation(m, x[None])
        assert (f == 0) == (numpy_says is not None), (x, c, m.max_condition)
        assert (f == 0) == (c > m.max_condition)
        refused += f == 0
    assert 0.3 < refused / len(Xr) < 0.7


@pytest.mark.parametrize("kernel", [False, True])
def test_blocks_prepared_in_their_ring_slots_are_the_whole_trajectory_exactly(setup, kernel):
    """The streamer prepares each ring block in place (the slot's arrays, a lead row before it for
    the check): what the cycle reads from every slot is the whole trajectory's sample, bit for bit,
    in the eight arrays the ring holds; the lead row holds the sample before the block; the four
    the cycle never reads (t, Xdot, Xddot, Jm) are the block's in the producer's own rows, NaN
    without memory in the cycle's views."""
    cfg, model = setup
    model = model if kernel else WithoutKernel(model)
    plan = reference_plan()
    whole = joint_block(model, plan, 0, 9000)
    n = 9000

    class Head:                                   # the reference plan's first n samples
        dt = plan.dt
        n_samples = n
        final_pose = whole.X[-1]

        def cartesian(self, k0, k1):
            return plan.cartesian(k0, k1)

    st = TrajectoryStreamer(model, Head(), lambda blk, k0, before, after: None, block_samples=2000,
                            slots=3, start_budget_s=float("inf"))
    try:
        st.prepare()
        ring = st.ring
        assert [ring.ready(b) for b in range(3)] == [True, True, True]
        for b in range(3):
            k0, k1 = ring.block_range(b)
            for name in RING_NAMES:
                np.testing.assert_array_equal(ring.slots[b][name][:k1 - k0], getattr(whole, name)[k0:k1],
                                              err_msg=f"block {b} {name}")
                if b > 0:
                    np.testing.assert_array_equal(ring._full[b][name][0], getattr(whole, name)[k0 - 1])
        ring.header[3] = 1                        # the cycle in block 1: block 3 may take slot 0
        assert st.step() is True and ring.ready(3) and not ring.ready(0)
        k0, k1 = ring.block_range(3)
        for name in RING_NAMES:
            np.testing.assert_array_equal(ring.slots[0][name][:k1 - k0], getattr(whole, name)[k0:k1])
        for name in PRIVATE_NAMES:                # the last block written, lead row included
            np.testing.assert_array_equal(ring._private[name][:k1 - k0 + 1], getattr(whole, name)[k0 - 1:k1])
        assert sorted(RING_NAMES + PRIVATE_NAMES) == sorted(NAMES) and "t" in PRIVATE_NAMES
        cycle = RingTrajectory.attach(ring.descriptor())
        try:
            for b in range(3):
                view = cycle._views[b]
                for name in PRIVATE_NAMES:
                    a = getattr(view, name)
                    assert a.shape[0] == ring.B + 1 and np.all(np.isnan(a)) and a.strides[0] == 0
                for name in RING_NAMES:
                    np.testing.assert_array_equal(getattr(view, name), ring.slots[b][name])
        finally:
            cycle.close()
    finally:
        st.close()


def test_blocks_checked_outside_the_ring_are_prepared_in_one_scratch_slot(setup):
    """The ahead-check prepares every block it does not hand to the cycle in one private slot,
    written in place block after block (no block's terms allocated per block): the check sees each
    block's terms of the whole trajectory bit for bit, with its lead row, in those same arrays."""
    cfg, model = setup
    plan = reference_plan()
    n, B = 9000, 2000
    whole = joint_block(model, plan, 0, n)

    class Head:
        dt = plan.dt
        n_samples = n
        final_pose = whole.X[-1]

        def cartesian(self, k0, k1):
            return plan.cartesian(k0, k1)

    seen = []

    def check(blk, k0, before, after):
        seen.append((k0, {name: getattr(blk, name).copy() for name in NAMES}, blk.Y))

    st = TrajectoryStreamer(model, Head(), check, block_samples=B, slots=3, start_budget_s=float("inf"))
    try:
        st.prepare()
        assert st.checked_blocks == 5 and [k0 for k0, _, _ in seen] == [0, B - 1, 2 * B - 1, 3 * B - 1, 4 * B - 1]
        for k0, values, _Y in seen:
            k1 = min(k0 + B + 2, n) if k0 else B + 1
            for name in NAMES:
                np.testing.assert_array_equal(values[name], getattr(whole, name)[k0:k1], err_msg=f"{k0} {name}")
        scratch = st._scratch["Y"]
        assert [np.shares_memory(Y, scratch) for _, _, Y in seen] == [False, False, False, True, True]
        assert seen[3][2].ctypes.data == seen[4][2].ctypes.data == scratch.ctypes.data
    finally:
        st.close()
