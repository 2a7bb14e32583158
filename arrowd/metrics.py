"""Tracking metrics of the paper, eqs. 25-28.

e_q = q_d - q (eq. 25's joint error; the controller's r uses the opposite sign, eq. 8), and the
Cartesian error e_c = J_m^+ e_q at the desired pose (the robot has no external sensor).

- RMS_J (26) = sqrt(sum over the joints of each joint's mean squared error), m;
- RMS_T (27) = the same over e_x, e_y, e_z, m;
- RMS_R (28) = sqrt(mean of e_theta^2), rad.
"""

from __future__ import annotations

import numpy as np


def rms_j(q_d: np.ndarray, q: np.ndarray) -> float:
    """RMS_J of eq. 26 in m, from (N, n) arrays."""
    e = np.asarray(q_d, dtype=float) - np.asarray(q, dtype=float)
    return float(np.sqrt(np.sum(np.mean(e * e, axis=0))))


def cartesian_errors(model, X_d: np.ndarray, q_d: np.ndarray, q: np.ndarray) -> np.ndarray:
    """e_c (N, 4) = J_m^+ (q_d - q) at the desired poses (eq. 25)."""
    return model.joint_to_cartesian_error(np.asarray(X_d, dtype=float),
                                          np.asarray(q_d, dtype=float) - np.asarray(q, dtype=float))


def tracking_rms(model, X_d: np.ndarray, q_d: np.ndarray, q: np.ndarray) -> dict:
    """{"rms_j_m", "rms_t_m", "rms_r_rad"} of eqs. 26-28 over all samples."""
    ec = cartesian_errors(model, X_d, q_d, q)
    ms = np.mean(ec * ec, axis=0)
    return {"rms_j_m": rms_j(q_d, q), "rms_t_m": float(np.sqrt(np.sum(ms[:3]))),
            "rms_r_rad": float(np.sqrt(ms[3]))}


def tracking_rms_paper_units(model, X_d, q_d, q) -> dict:
    """The same as Table 3 prints it: {"rms_j_mm", "rms_t_mm", "rms_r_deg"}."""
    m = tracking_rms(model, X_d, q_d, q)
    return {"rms_j_mm": m["rms_j_m"] * 1e3, "rms_t_mm": m["rms_t_m"] * 1e3,
            "rms_r_deg": float(np.degrees(m["rms_r_rad"]))}


def improvement_pct(before: float, after: float) -> float:
    """100 (before - after) / before."""
    return 100.0 * (before - after) / before
