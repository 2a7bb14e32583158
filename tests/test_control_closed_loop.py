"""Closed loops on the software plant at reduced length: ordering, convergence, signs, reproducibility.

Each loop has the cycle's one-period transport delay (docs/CONVENTIONS.md): the force computed from the
measurement at t_k acts over [t_k+1, t_k+2].
"""

from dataclasses import replace

import numpy as np
import pytest

from arrowd.config import load_config
from arrowd.control import VelocityEstimator, make_controller
from arrowd.metrics import rms_j
from arrowd.trajectory import plan_moves, reference_trajectory
from sim_plant.dynamics import RobotPlant

DT = 2e-4


def run(model, traj, name, ccfg, pcfg, *, seed=None, swap_error_sign=False, stop_at_m=None):
    """(true q (N, 6), controller) of one closed loop; swap_error_sign builds r from eq. 25's
    e_q = q_d - q instead of eq. 8's q - q_d."""
    plant = RobotPlant(model, pcfg, DT, seed=seed, X0=traj.X[0])
    ctrl = make_controller(name, ccfg, DT)
    vel = VelocityEstimator(DT, 6, ccfg.velocity_cutoff_hz)
    off = plant.encoder_offsets_m
    q0 = plant.measured_positions() - off
    ctrl.reset(q0)
    vel.reset(q0)
    Q = np.full((len(traj), 6), np.nan)
    pending = np.zeros(6)
    for k in range(len(traj)):
        qm = plant.measured_positions() - off
        Q[k] = plant.q
        if stop_at_m is not None and np.max(np.abs(plant.q - traj.q[k])) > stop_at_m:
            break
        v = vel.update(qm)
        if swap_error_sign:       # q - q_d -> q_d - q: pass the roles swapped
            out = ctrl.step(traj.q[k], traj.qdot[k], qm, v, traj.qddot[k], traj.Y[k], traj.R[k])
        else:
            out = ctrl.step(qm, v, traj.q[k], traj.qdot[k], traj.qddot[k], traj.Y[k], traj.R[k])
        plant.step(pending)
        pending[:] = out.force_n
    return Q, ctrl


@pytest.fixture(scope="module")
def cfg(config_path):
    return load_config(config_path)


@pytest.fixture(scope="module")
def short_traj(model):
    start, moves, _ = reference_trajectory(3)
    return plan_moves(model, start, moves, DT, rest_before_s=0.3, rest_between_s=0.1, rest_after_s=0.2)


@pytest.fixture(scope="module")
def loops(model, cfg, short_traj):
    return {name: run(model, short_traj, name, cfg.control, cfg.plant) for name in ("pd", "l1", "extended_l1")}


def test_controller_ordering(short_traj, loops):
    e = {k: rms_j(short_traj.q, Q) for k, (Q, _) in loops.items()}
    assert e["extended_l1"] < 0.6 * e["l1"]
    assert e["l1"] < 0.8 * e["pd"]
    assert 2e-5 < e["l1"] < 1e-4          # the figure of the full run is 4.96e-5 m


def test_theta_hat_converges_toward_the_true_masses(model, loops):
    th = loops["extended_l1"][1].estimates()["Theta_hat"]
    ratio = th[:3] / model.theta_true[:3]
    # 2.8 s of translations: the masses are on their way (full run: 0.87, 0.91, 0.97)
    assert np.all(ratio > 0.5) and np.all(ratio < 1.15)
    assert ratio[2] > 0.85                # m_p carries gravity and converges first
    assert abs(th[3]) < 0.05              # I_p barely moves without rotations (paper, Fig. 6)


def test_sign_of_eq_25_error_destabilises_the_loop(model, cfg, short_traj):
    """Eq. 25 reports e_q = q_d - q while eq. 8 builds r from q - q_d; building r from eq. 25's
    error turns A_m r into positive feedback: the robot runs away within a few milliseconds."""
    n = int(0.2 / DT)
    sub = short_traj.head(n)
    good, _ = run(model, sub, "l1", cfg.control, cfg.plant)
    bad, _ = run(model, sub, "l1", cfg.control, cfg.plant, swap_error_sign=True, stop_at_m=5e-3)
    assert np.nanmax(np.abs(good - sub.q)) < 2e-4
    assert np.nanmax(np.abs(bad - sub.q)) > 5e-3


def test_exactly_reproducible_for_a_seed(model, cfg):
    start, moves, _ = reference_trajectory(1)
    traj = plan_moves(model, start, moves, DT, rest_before_s=0.05, rest_after_s=0.0)
    pcfg = replace(cfg.plant, encoder_noise_counts=1.0)
    a, ca = run(model, traj, "extended_l1", cfg.control, pcfg, seed=3)
    b, cb = run(model, traj, "extended_l1", cfg.control, pcfg, seed=3)
    c, _ = run(model, traj, "extended_l1", cfg.control, pcfg, seed=4)
    assert np.array_equal(a, b)
    assert np.array_equal(ca.estimates()["Theta_hat"], cb.estimates()["Theta_hat"])
    assert not np.array_equal(a, c)
