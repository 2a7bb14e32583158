"""The speed-ups of the lockstep path give the results of the code they replace, to rounding."""

from dataclasses import replace

import numpy as np
import pytest

from arrowd.config import load_config
from sim_plant.dynamics import RobotPlant

from oracles.plant_dynamics import PlantDynamicsOracle

DT = 2e-4


def _run(model, plant_cfg, fused: bool, n: int = 1500):
    p = PlantDynamicsOracle(model, plant_cfg, DT, seed=3, fused=fused)
    force = np.array([40.0, -30.0, 60.0, 55.0, 35.0, -45.0])
    rows = []
    for k in range(n):
        brakes = np.array([k < 150] * 3 + [k < 250 or k > 1300] * 3)
        p.step(force * np.sin(k * 0.01), brakes)
        rows.append(np.r_[p.q, p.qdot, p.X, p.Xdot, p.force_act_n, p.measured_positions()])
    return np.array(rows)


def test_fused_rk4_stages_equal_the_numpy_stages(model, config_path):
    """Every effect on (friction, ripple, lag, quantisation, brakes engaging and releasing), and
    the rigid plant: the fused scalar stages follow the numpy ones to rounding."""
    cfg = load_config(config_path).plant
    rigid = replace(cfg, viscous_enabled=False, coulomb_enabled=False, ripple_enabled=False,
                    lag_enabled=False, quantisation_enabled=False)
    for pc in (cfg, rigid, replace(cfg, substeps=3)):
        ref, fast = _run(model, pc, False), _run(model, pc, True)
        assert np.ptp(ref[:, :6], axis=0).max() > 0.05                    # it moved
        assert np.max(np.abs(ref[:, :6] - fast[:, :6])) < 1e-12           # q, m
        assert np.max(np.abs(ref[:, 6:12] - fast[:, 6:12])) < 1e-9        # qdot, m/s
        np.testing.assert_allclose(fast[:, 12:20], ref[:, 12:20], rtol=0, atol=1e-9)
        np.testing.assert_allclose(fast[:, 20:26], ref[:, 20:26], rtol=0, atol=1e-9)
        assert np.array_equal(fast[:, 26:], ref[:, 26:])                    # encoder counts


def test_fused_stage_equals_accel(model):
    p = PlantDynamicsOracle(model, None, DT)
    p._braked[:] = [True, False, True, False, False, True]
    p._brake_pos[:] = np.where(p._braked, p.q + 1e-4, np.nan)
    rng = np.random.default_rng(1)
    for _ in range(20):
        X = model.home_pose + rng.uniform([-0.3, -0.07, -0.08, -0.3], [0.3, 0.07, 0.08, 0.3])
        V = rng.normal(size=4) * [1, 0.3, 0.3, 2]
        f = rng.normal(size=6) * 100
        a = p._stage(X.tolist(), V.tolist(), f.tolist(), p._effects())
        np.testing.assert_allclose(a, p._accel(X, V, f), rtol=1e-11, atol=1e-9)


def test_copyable_message_deep_copy_is_an_independent_equal_frame():
    import copy

    from drivers.master import CopyableMessage

    m = CopyableMessage(arbitration_id=0x181, data=bytearray(b"\x27\x02\x10\x00\x00\x00"),
                        is_extended_id=False, is_fd=True, bitrate_switch=True, channel="arrow0")
    c = copy.deepcopy(m)
    assert type(c) is CopyableMessage and c.equals(m, timestamp_delta=None)
    assert (c.is_fd, c.bitrate_switch, c.is_extended_id, c.dlc, c.channel) == (True, True, False, 6, "arrow0")
    m.data[0] = 0
    assert c.data[0] == 0x27                       # its own buffer


def test_a_pair_bus_carries_socketcan_frames_to_the_other_end_only():
    import can

    from drivers.canframe import CAN_MTU, CANFD_MTU, exact_filters, filter_bytes
    from drivers.pairbus import bus_pair

    a, b = bus_pair("perf-eq")
    try:
        a.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x00", is_extended_id=False))
        got = b.recv(0.1)
        assert got.arbitration_id == 0x201 and bytes(got.data) == b"\x0f\x00\x10\x00" and not got.is_fd
        assert a.recv(0.0) is None                                       # no own echo
        b.send(can.Message(arbitration_id=0x181, data=bytes(10), is_fd=True, is_extended_id=False))
        tx, rx = b.raw_frame_sockets()
        buf = bytearray(CANFD_MTU)
        assert a.socket.recv_into(buf) == CANFD_MTU                      # the struct canfd_frame itself
        assert int.from_bytes(buf[:4], "little") == 0x181 and buf[4] == 10
        a.set_can_filter_bytes(filter_bytes(exact_filters([0x701])))
        b.send(can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        assert a.recv(0.1).arbitration_id == 0x701                       # filtered
        tx.send(bytes(CAN_MTU))                                          # raw classic frame, id 0
    finally:
        for bus in (a, b):
            bus.shutdown()


def _can_hold_run(fast_bus: bool, cycles: int = 400):
    """Enable and hold on the soft plant over CAN in lockstep; q and force of every cycle."""
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model
    from arrowd.config.bus import network_settings
    from arrowd.loop.cycle import Cycle
    from drivers.master import Master
    from sim_plant.plant import plant_from_config

    from cyclehelp import sim_config

    cfg = sim_config()
    model = load_model(cfg)
    if fast_bus:
        hw = CanopenHardware.from_config(cfg, model)
    else:                                            # python-can's own virtual buses
        plant = plant_from_config(cfg, lockstep=True)
        hw = CanopenHardware(Master(network_settings(cfg), pump=plant.process_pending,
                                    clock=lambda: plant.t), plant)
    cyc = Cycle(cfg, model, hw)
    cyc.open()
    rows = []
    try:
        for k in range(cycles):
            if k == 5:
                cyc.offsets[:] = -hw.plant.dynamics.encoder_offsets_m
                cyc.homed = True
                cyc.safety.check_limits = True
                cyc.submit("enable")
            cyc.step()
            rows.append(np.r_[cyc.q, cyc.force])
        assert cyc.state == "ready"
    finally:
        cyc.shutdown()
    return np.array(rows)


def test_lockstep_bus_gives_the_same_run_as_python_can_virtual_buses():
    a, b = _can_hold_run(False), _can_hold_run(True)
    assert np.ptp(a[:, 6:], axis=0).max() > 1.0        # the controller worked
    assert np.array_equal(a, b)


def _closed_run(model, plant_cfg, compiled: bool, n: int = 4000, fused: bool = True):
    """A closed loop on the plant (joint PD on the encoder plus a push), every brake engaging and
    releasing; every step's q, qdot, X, Xdot, actual force, command and encoder reading."""
    p = RobotPlant(model, plant_cfg, DT, seed=3) if compiled else \
        PlantDynamicsOracle(model, plant_cfg, DT, seed=3, fused=fused)
    q0 = p.measured_positions()
    prev = q0.copy()
    push = np.array([40.0, -30.0, 60.0, 55.0, 35.0, -45.0])
    rows = []
    for k in range(n):
        m = p.measured_positions()
        force = -2e4 * (m - q0) - 2e2 * (m - prev) / DT + push * np.sin(k * 0.01)
        prev = m
        brakes = np.array([k < 150 or 2000 < k < 2300] * 3 + [k < 250 or k > 3300] * 3)
        p.step(force, brakes)
        rows.append(np.r_[p.q, p.qdot, p.X, p.Xdot, p.force_act_n, p.force_cmd_n, m])
    return np.array(rows), p


def _assert_close(a, b, rtol=1e-12):
    """Equal to rtol relative to each column's scale (columns near zero: to the scale of the run)."""
    scale = np.maximum(np.max(np.abs(a), axis=0), 1e-9)
    assert np.all(np.abs(a - b) <= rtol * scale), np.max(np.abs(a - b) / scale)


def test_compiled_kernels_equal_the_python_stages(model, config_path):
    """The numba step (brakes, quantisation, lag, friction, ripple, payload step, substeps) follows
    the fused Python stages to 1e-12 relative over a closed run of 4000 steps."""
    cfg = load_config(config_path).plant
    cases = (replace(cfg, payload_kg=1.5, payload_at_s=0.3),
             replace(cfg, substeps=3, payload_kg=0.5, payload_at_s=0.05),
             replace(cfg, viscous_enabled=False, coulomb_enabled=False, ripple_enabled=False,
                     lag_enabled=False, quantisation_enabled=False, encoder_quantisation_enabled=False),
             replace(cfg, encoder_noise_counts=0.7))
    for pc in cases:
        (ref, pr), (fast, pf) = _closed_run(model, pc, False), _closed_run(model, pc, True)
        assert type(pf) is RobotPlant and type(pr) is PlantDynamicsOracle
        assert np.ptp(ref[:, :6], axis=0).max() > 1e-3                  # it moved
        assert np.max(np.abs(ref[:, 6:12])) > 1e-3
        _assert_close(ref, fast)
        assert pf.payload_kg == pr.payload_kg == pc.payload_kg and pf.t == pr.t
        assert np.array_equal(pf._P_ma, pr._ma) and np.array_equal(pf._P_mp, pr._mp)


def test_compiled_kernels_equal_the_numpy_reference(model, config_path):
    cfg = replace(load_config(config_path).plant, payload_kg=1.0, payload_at_s=0.1)
    ref, _ = _closed_run(model, cfg, False, n=2500, fused=False)
    fast, _ = _closed_run(model, cfg, True, n=2500)
    scale = np.maximum(np.max(np.abs(ref), axis=0), 1e-9)
    assert np.max(np.abs(ref - fast) / scale) < 1e-9                   # numpy's solve vs Cholesky
    assert np.array_equal(ref[:, -6:], fast[:, -6:])                    # encoder counts


def test_compiled_plant_never_compiles_inside_a_step(model):
    """The kernels are compiled at construction; lists, int arrays and None brakes reuse them."""
    from sim_plant import kernels

    p = RobotPlant(model, None, DT)
    sigs = {k: len(getattr(kernels, k).signatures) for k in ("step", "joint_state", "measure")}
    assert all(v >= 1 for v in sigs.values())
    p.step([1, 2, 3, 4, 5, 6])
    p.step(np.arange(6), [True] * 6)
    p.step(np.zeros(6, dtype=np.float32), np.zeros(6, dtype=np.int64))
    p.sample()
    p.measured_positions()
    assert sigs == {k: len(getattr(kernels, k).signatures) for k in sigs}


def test_compiled_plant_takes_rebound_state_and_offsets(model):
    """An attribute rebound from outside (a teleported robot, new offsets) is used by the next step
    as the Python path uses it."""
    ps = [PlantDynamicsOracle(model, None, DT), RobotPlant(model, None, DT)]
    X = model.home_pose + np.array([0.05, 0.01, -0.02, 0.1])
    for p in ps:
        p.X = X.copy()
        p.Xdot = np.array([0.1, 0.0, 0.05, -0.2])
        p.encoder_offsets_m = np.full(6, 0.002)
        for _ in range(50):
            p.step(np.full(6, 20.0))
    assert ps[1].X is ps[1]._views[0]
    _assert_close(np.r_[ps[0].X, ps[0].q], np.r_[ps[1].X, ps[1].q])
    assert np.array_equal(ps[0].measured_positions(), ps[1].measured_positions())
    assert ps[0].sample()[:2] == ps[1].sample()[:2]


def test_compiled_plant_raises_plant_diverged_on_a_non_finite_state(model):
    from sim_plant.plant import PlantDiverged

    p = RobotPlant(model, None, DT)
    p.step(np.zeros(6))
    p.q[2] = np.nan
    assert p.sample()[2] is False and np.isnan(p.measured_positions()[2])
    p.X[0] = np.inf
    with pytest.raises(PlantDiverged, match="diverged"):
        p.step(np.zeros(6))
