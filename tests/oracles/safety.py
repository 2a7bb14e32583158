"""Oracle: the safety checks in numpy and Python floats (``kernels.safety_check`` and
``kernels.count_feedback`` are held to them); the faults are described by
``arrowd.safety.SafetyMonitor``'s own descriptions, which are not what is tested here."""

from __future__ import annotations

import math

import numpy as np

from arrowd.safety import Fault, SafetyMonitor


class SafetyOracle(SafetyMonitor):
    """``SafetyMonitor`` with ``check`` and ``count_feedback`` written again in numpy."""

    def count_feedback(self, fresh: np.ndarray) -> Fault | None:
        m = self.missing_cycles
        limit = self.cfg.feedback_missing_cycles
        for i, ok in enumerate(fresh.tolist()):
            if ok:
                m[i] = 0
                continue
            m[i] += 1
            if m[i] >= limit:
                return self._missing(i, int(m[i]))
        return None

    def check(self, q: np.ndarray, q_d: np.ndarray, qdot_d: np.ndarray, force: np.ndarray,
              saturated: np.ndarray, motion: bool, R: np.ndarray | None = None,
              bridged: bool = False) -> Fault | None:
        qs, qds, fs = q.tolist(), q_d.tolist(), force.tolist()
        isfinite = math.isfinite
        for i in range(self.n):
            if not (isfinite(qs[i]) and isfinite(fs[i]) and isfinite(qds[i])):
                return self._non_finite(qs, qds, fs)
        if self.check_limits:
            lo, hi = self.low, self.high
            for i in range(self.n):
                if not lo <= qs[i] <= hi:
                    return self._joint_limit(i, qs[i])
        sat = self.sat_cycles
        rc = self.residual_cycles
        if not motion:
            sat[:] = 0
            rc[0] = 0
            return None
        suspect = False             # a reading no pose explains: no following error on it
        if bridged:
            pass                    # no reading to test: the count stands
        elif R is not None and self.check_limits:
            i = self._inconsistent_encoder(q, q_d, R)
            if i < 0:
                rc[0] = 0
            else:
                rc[0] += 1
                if rc[0] >= self.cfg.encoder_residual_cycles:
                    return self._encoder_inconsistent(i, q, q_d, R)
                suspect = True
        else:
            rc[0] = 0
        base = self.cfg.following_error_m
        per_speed = self.cfg.following_error_per_speed_s
        worst, worst_i = 0.0, -1
        for i, v in enumerate([] if suspect else qdot_d.tolist()):
            excess = abs(qds[i] - qs[i]) - (base + per_speed * abs(v))
            if excess > worst:
                worst, worst_i = excess, i
        if worst_i >= 0:
            return self._following_error(worst_i, qds[worst_i], qs[worst_i], worst)
        limit = self.sat_limit_cycles
        for i, on in enumerate(saturated.tolist()):
            sat[i] = sat[i] + 1 if on else 0
            if sat[i] >= limit:
                return self._saturation(i, fs[i], int(sat[i]))
        return None

    def _inconsistent_encoder(self, q, q_d, R) -> int:
        """The 0-based drive whose reading the others contradict, else -1."""
        z, b, e = self._residuals(q, q_d, R)
        if not float(np.max(z)) > self.cfg.encoder_residual_m:
            return -1
        cost = np.where(z > 0.0, b * b - 2.0 * e * b, np.inf)    # ||e - b_i e_i||^2 - ||e||^2
        return int(np.argmin(cost))
