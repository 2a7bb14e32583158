"""RMS metrics of eqs. 25-28."""

import numpy as np
import pytest

from arrowd.metrics import (
    cartesian_errors,
    improvement_pct,
    rms_j,
    tracking_rms,
    tracking_rms_paper_units,
)


def test_rms_j_is_root_of_summed_mean_squares():
    q_d = np.zeros((4, 6))
    q = np.zeros((4, 6))
    q[:, 0] = [1, -1, 1, -1]          # mean square 1
    q[:2, 3] = 2                      # mean square 2
    assert rms_j(q_d, q) == pytest.approx(np.sqrt(3.0))


def test_cartesian_rms_from_a_known_platform_error(model):
    X = np.tile(model.home_pose, (100, 1))
    e_c = np.zeros((100, 4))
    e_c[:, 0] = 1e-5 * np.sin(np.arange(100))
    e_c[:, 3] = 2e-4
    Jm = model.inverse_jacobian(model.home_pose)
    q_d = model.inverse_kinematics(X)
    q = q_d - e_c @ Jm.T             # e_q = q_d - q = J_m e_c
    assert np.allclose(cartesian_errors(model, X, q_d, q), e_c, atol=1e-15)
    m = tracking_rms(model, X, q_d, q)
    assert m["rms_t_m"] == pytest.approx(np.sqrt(np.mean(e_c[:, 0] ** 2)))
    assert m["rms_r_rad"] == pytest.approx(2e-4)
    p = tracking_rms_paper_units(model, X, q_d, q)
    assert p["rms_r_deg"] == pytest.approx(np.degrees(2e-4))
    assert p["rms_j_mm"] == pytest.approx(1e3 * m["rms_j_m"])
    assert improvement_pct(0.0496, 0.0102) == pytest.approx(79.44, abs=0.01)
