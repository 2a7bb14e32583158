"""The speed-ups of the lockstep path give the results of the code they replace, to rounding."""

from dataclasses import replace

import numpy as np

from arrowd.config import load_config
from sim_plant.dynamics import RobotPlant

DT = 2e-4


def _run(model, plant_cfg, fused: bool, n: int = 1500):
    p = RobotPlant(model, plant_cfg, DT, seed=3)
    p._fused = fused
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
    p = RobotPlant(model, None, DT)
    p._braked[:] = [True, False, True, False, False, True]
    p._brake_pos[:] = np.where(p._braked, p.q + 1e-4, np.nan)
    rng = np.random.default_rng(1)
    for _ in range(20):
        X = model.home_pose + rng.uniform([-0.3, -0.07, -0.08, -0.3], [0.3, 0.07, 0.08, 0.3])
        V = rng.normal(size=4) * [1, 0.3, 0.3, 2]
        f = rng.normal(size=6) * 100
        a = p._stage(X.tolist(), V.tolist(), f.tolist(), p._effects())
        np.testing.assert_allclose(a, p._accel(X, V, f), rtol=1e-11, atol=1e-9)
