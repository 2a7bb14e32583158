"""The software plant: dynamics against the model, integrator accuracy, effects, sensors, brakes."""

from dataclasses import replace

import numpy as np
import pytest

from arrowd.config import config_from_text, load_config
from arrowd.errors import ConfigError
from arrowd.metrics import rms_j
from arrowd.trajectory import plan_moves, reference_trajectory
from sim_plant.config import PlantConfig
from sim_plant.dynamics import RobotPlant

from oracles.plant_dynamics import PlantDynamicsOracle

DT = 2e-4
RIGID = PlantConfig(viscous_enabled=False, coulomb_enabled=False, ripple_enabled=False,
                    lag_enabled=False, quantisation_enabled=False, encoder_quantisation_enabled=False,
                    encoder_offsets_m=np.zeros(6))


@pytest.fixture(scope="module")
def cfg(config_path):
    return load_config(config_path)


def test_lean_dynamics_match_the_model(model):
    """The numpy stages the kernels are held to (tests/oracles) are the model's forward dynamics."""
    p = PlantDynamicsOracle(model, RIGID, DT)
    rng = np.random.default_rng(0)
    for _ in range(20):
        X = model.home_pose + rng.uniform([-0.3, -0.07, -0.08, -0.3], [0.3, 0.07, 0.08, 0.3])
        V = rng.normal(size=4) * [1, 0.3, 0.3, 2]
        f = rng.normal(size=6) * 100
        assert np.allclose(p._accel(X, V, f), model.forward_dynamics(X, V, f), rtol=1e-12, atol=1e-10)
        q, qdot, Jm, _ = p._kin(X, V)
        assert np.allclose(q, model.inverse_kinematics(X), atol=1e-14)
        assert np.allclose(Jm, model.inverse_jacobian(X), atol=1e-13)


def test_rk4_with_exact_lag_converges(model, cfg):
    """A coasting, pushed robot with every effect on: one RK4 step per 200 us agrees with 16 to
    within a micrometre after 0.2 s."""
    force = np.array([40.0, -30.0, 60.0, 55.0, 35.0, -45.0])
    ends = []
    for sub in (1, 16):
        p = RobotPlant(model, replace(cfg.plant, substeps=sub), DT)
        for k in range(1000):
            p.step(force * np.sin(k * 0.02))
        ends.append(p.q.copy())
    assert np.max(np.abs(ends[0] - ends[1])) < 1e-6
    assert np.max(np.abs(ends[0] - model.inverse_kinematics(model.home_pose))) > 1e-3   # it moved


def test_current_loop_lag_is_exact(model):
    cfgl = replace(RIGID, lag_enabled=True)
    p = RobotPlant(model, cfgl, DT)
    u = np.full(6, 50.0)
    p.step(u)
    assert np.allclose(p.force_act_n, 50.0 * (1 - np.exp(-DT / 2e-4)))


def test_halving_the_step_changes_the_rms_error_by_less_than_one_percent(model, cfg):
    from tests.test_control_closed_loop import run

    start, moves, _ = reference_trajectory(1)
    traj = plan_moves(model, start, moves, DT, rest_before_s=0.05, rest_after_s=0.1)
    e = []
    for sub in (1, 2):
        Q, _ = run(model, traj, "l1", cfg.control, replace(cfg.plant, substeps=sub))
        e.append(rms_j(traj.q, Q))
    assert abs(e[1] - e[0]) / e[1] < 0.01


def test_encoder_offsets_quantisation_and_noise(model):
    c = replace(PlantConfig(), encoder_offsets_m=np.arange(6) * 0.01)
    p = RobotPlant(model, c, DT)
    m = p.measured_positions()
    assert np.allclose(m - p.q, np.arange(6) * 0.01, atol=0.51e-7)
    assert np.allclose(np.round(m / 1e-7) * 1e-7, m, atol=1e-15, rtol=0)
    r = RobotPlant(model, PlantConfig(seed=5), DT)
    assert np.all(np.abs(r.encoder_offsets_m) <= 0.03) and np.ptp(r.encoder_offsets_m) > 0.005
    assert np.array_equal(r.encoder_offsets_m, RobotPlant(model, PlantConfig(seed=5), DT).encoder_offsets_m)
    n = RobotPlant(model, replace(c, encoder_noise_counts=1.0), DT)
    reads = np.array([n.measured_positions() for _ in range(200)]) - n.q - n.encoder_offsets_m
    assert 0.7e-7 < np.std(reads) < 1.5e-7


def test_home_switches_come_from_the_robot_config(model):
    p = RobotPlant(model, PlantConfig(), DT)
    assert np.array_equal(p.home_switch_m, model.config.home_switch_m)
    p.q = p.home_switch_m + np.array([1e-3, -1e-3, 1e-3, -1e-3, 1e-3, -1e-3])
    assert p.home_switches().tolist() == [True, False, True, False, True, False]


def test_a_fully_braked_robot_stays_put_and_a_free_one_falls(model):
    p = RobotPlant(model, PlantConfig(), DT)
    q0 = p.q.copy()
    brakes = np.ones(6, dtype=bool)
    for _ in range(2500):
        p.step(np.full(6, 100.0), brakes)     # a disabled drive makes no force
    assert np.max(np.abs(p.q - q0)) < 2e-4
    assert np.max(np.abs(p.qdot)) < 1e-3
    for _ in range(500):
        p.step(np.zeros(6))
    assert p.X[2] < model.home_pose[2] - 0.01


def test_payload_step_adds_platform_mass(model):
    p = RobotPlant(model, replace(PlantConfig(), payload_kg=2.0, payload_at_s=0.001), DT)
    p.step(np.zeros(6))
    assert p.theta[2] == pytest.approx(model.theta_true[2])
    for _ in range(5):
        p.step(np.zeros(6))
    assert p.theta[2] == pytest.approx(model.theta_true[2] + 2.0) and p.payload_kg == 2.0


def test_force_quantisation_in_drive_units(model):
    p = RobotPlant(model, PlantConfig(), DT)
    p.step(np.array([0.33, -0.29, 10.05, 0.0, 199.99, -0.1]))
    assert np.allclose(p.force_cmd_n, [0.4, -0.2, 10.0, 0.0, 200.0, -0.0])


def test_plant_section_parses_and_rejects_typos(config_path):
    import re

    text = config_path.read_text()
    src = str(config_path)
    cfg = config_from_text(text, src)
    assert cfg.plant.viscous_n_s_per_m == 20.0 and cfg.plant.force_quantum_n == pytest.approx(0.2)
    # the file without its plant section (the block up to the next top-level key)
    base = re.sub(r"\nplant:.*?(?=\n[A-Za-z_]|\Z)", "", text, flags=re.S)
    assert "\nplant:" not in base
    assert config_from_text(base, src).plant == PlantConfig()
    with pytest.raises(ConfigError, match="plant.viscous_friction.n_s_per_mm"):
        config_from_text(base + "\nplant:\n  viscous_friction: {n_s_per_mm: 3}\n", src)
    with pytest.raises(ConfigError, match="offsets_m"):
        config_from_text(base + "\nplant:\n  encoder: {offsets_m: [1, 2]}\n", src)
    rt = config_from_text(base + "\nplant:\n  realtime: {cpus: [0], priority: 70, idle_poll: true}\n", src)
    assert (rt.plant.realtime_cpus, rt.plant.realtime_priority, rt.plant.realtime_idle_poll) == ((0,), 70, True)
    assert config_from_text(base + "\nplant:\n  realtime: {cpus: [0]}\n", src).plant.realtime_idle_poll is False
    with pytest.raises(ConfigError, match=r"plant.realtime.idle_poll: needs the CPUs to poll"):
        config_from_text(base + "\nplant:\n  realtime: {idle_poll: true}\n", src)
    with pytest.raises(ConfigError, match=r"plant.realtime.idle_poll"):
        config_from_text(base + "\nplant:\n  realtime: {cpus: [0], idle_poll: 3}\n", src)


def test_a_diverged_plant_is_a_clear_error_not_a_nan_frame():
    from arrowd.config import load_config
    from sim_plant.plant import PlantDiverged, plant_from_config

    from conftest import CONFIG

    cfg = load_config(CONFIG)
    sim = plant_from_config(cfg, lockstep=True)
    try:
        sim.start()
        sim.dynamics.q[0] = float("nan")             # what a run-away integration leaves
        with pytest.raises(PlantDiverged, match="diverged"):
            sim._on_sync(0, 0.0)
    finally:
        sim.close()


def test_a_sync_answered_in_the_receiving_kernel_of_a_diverged_plant_is_a_clear_error():
    """The lockstep pair's SYNC, answered in ``drive_kernels.drain_port``: the same error, and no
    TPDO carries the non-finite reading."""
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model
    from sim_plant.plant import PlantDiverged

    from cyclehelp import sim_config

    cfg = sim_config()
    hw = CanopenHardware.from_config(cfg, load_model(cfg))
    try:
        sim = hw.plant
        assert sim._sync_in_kernel == [True]
        hw.open()
        sim.process_pending()                        # the first SYNC: answered in the kernel
        assert sim.syncs_in_kernel == 1 and sim.syncs == 1
        sent = sim._batches[0].count
        hw.read(0.0)
        sim.dynamics.q[0] = float("nan")
        hw.write(np.zeros(sim.n))                    # RPDOs and the next SYNC
        with pytest.raises(PlantDiverged, match="diverged"):
            sim.process_pending()
        assert sim.syncs_in_kernel == 1 and sim.syncs == 1
        assert sim._batches[0].count == sent == 0    # nothing queued for the diverged SYNC
    finally:
        hw.close()


def test_the_step_kernel_moves_the_plant_as_the_python_step_does():
    """``SimPlant._step`` in one kernel call (``drive_kernels.forces_step``) against the drives'
    forces and ``RobotPlant.step`` called from Python: the same state bit for bit, over single and
    multiple steps, a jammed carriage, the brakes of a disabled drive and a payload picked up."""
    from arrowd.config import load_config
    from sim_plant import drive_kernels as K
    from sim_plant.plant import plant_from_config

    from conftest import CONFIG

    cfg = load_config(CONFIG)
    plants = [plant_from_config(cfg, lockstep=True) for _ in range(2)]
    try:
        kernel, python = plants
        assert kernel._step_ctx is not None
        python._step_ctx = None
        for sim in plants:
            ist = sim.bank.ist
            ist[:, K.C_STATE], ist[:, K.C_MODE] = K.S_OE, 10       # enabled, cyclic torque
            ist[:, K.C_APPLIED] = [120, -80, 40, 0, -150, 90]    # per mille of the rated force
            ist[3, K.C_STATE] = K.S_SOD                          # drive 4 disabled: braked
        moved = []
        for k, n in enumerate((1, 1, 3, 1, 2, 1, 1)):
            if k == 2:
                for sim in plants:
                    sim.jam(1, 400.0)
            if k == 4:
                for sim in plants:
                    sim.dynamics.add_payload(5.0)
            for sim in plants:
                sim._step(n)
            a, b = (sim.dynamics for sim in plants)
            assert a.t == b.t
            assert np.array_equal(a._S, b._S, equal_nan=True), f"step {k}"
            assert np.array_equal(kernel._brakes, python._brakes)
            moved.append(a.q.copy())
        assert np.abs(moved[-1] - moved[0]).max() > 1e-7           # the forces moved the robot
        assert kernel._brakes[1] and kernel._brakes[3] and not kernel._brakes[0]
    finally:
        for sim in plants:
            sim.close()
