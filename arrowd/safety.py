"""Safety checks of the cycle: each limit is a named fault with its cause, drive and values.

``SafetyMonitor.check`` runs once per cycle on preallocated buffers and returns ``None`` or a
:class:`Fault`.  Reactions (controlled stop or quick stop) are chosen by the cycle from
``Fault.drives_healthy``: a limit broken by the motion (following error, joint limit, saturation,
NaN, overruns) leaves the drives able to decelerate the robot; a drive fault, an EMCY, a lost
heartbeat or missing feedback does not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from arrowd.config.daemon import SafetyConfig

#: fault kind -> True when the drives can still execute a controlled stop
FAULT_KINDS = {
    "joint_limit": True,
    "following_error": True,
    "force_saturation": True,
    "non_finite": False,        # the measurement or the controller is broken: quick stop
    "overruns": True,
    "trajectory": True,
    "homing_failed": True,
    "feedback_missing": False,
    "heartbeat_lost": False,
    "emcy": False,
    "drive_fault": False,
    "cycle_exception": False,
    "cycle_process_died": False,
}


@dataclass
class Fault:
    kind: str
    message: str
    drive: int | None = None              #: 1-based drive number, None when not one drive's
    values: dict = field(default_factory=dict)

    @property
    def drives_healthy(self) -> bool:
        return FAULT_KINDS.get(self.kind, False)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "drive": self.drive, "message": self.message, "values": self.values}


class SafetyMonitor:
    """Per-cycle limits on feedback and commands."""

    def __init__(self, cfg: SafetyConfig, n: int, dt: float, joint_low_m: float, joint_high_m: float):
        self.cfg = cfg
        self.n = n
        self.dt = dt
        self.low = joint_low_m
        self.high = joint_high_m
        self.sat_limit_cycles = max(1, int(round(cfg.saturation_time_s / dt)))
        self.sat_cycles = np.zeros(n, dtype=np.int64)
        self.missing_cycles = np.zeros(n, dtype=np.int64)
        self._err = np.zeros(n)
        self._win = np.zeros(n)
        self._overrun_ring = np.zeros(cfg.overrun_window_cycles, dtype=np.int8)
        self._overrun_sum = 0
        self._k = 0
        self.check_limits = True        #: joint limits only mean something once homed

    def reset(self) -> None:
        self.sat_cycles[:] = 0
        self.missing_cycles[:] = 0
        self._overrun_ring[:] = 0
        self._overrun_sum = 0

    def count_feedback(self, fresh: np.ndarray) -> Fault | None:
        """Count cycles without a TPDO per drive; N in a row is a fault."""
        self.missing_cycles += 1
        self.missing_cycles[fresh] = 0
        worst = int(np.argmax(self.missing_cycles))
        if self.missing_cycles[worst] >= self.cfg.feedback_missing_cycles:
            return Fault("feedback_missing", f"drive {worst + 1}: no feedback (TPDO) for "
                         f"{int(self.missing_cycles[worst])} cycles in a row", worst + 1,
                         {"cycles": int(self.missing_cycles[worst])})
        return None

    def count_overrun(self, overran: bool) -> Fault | None:
        i = self._k % self._overrun_ring.size
        self._overrun_sum += int(overran) - int(self._overrun_ring[i])
        self._overrun_ring[i] = overran
        self._k += 1
        if self._overrun_sum >= self.cfg.overrun_limit:
            return Fault("overruns", f"{self._overrun_sum} cycle overruns within the last "
                         f"{self._overrun_ring.size} cycles (limit {self.cfg.overrun_limit})",
                         None, {"overruns": self._overrun_sum})
        return None

    def check(self, q: np.ndarray, q_d: np.ndarray, qdot_d: np.ndarray, force: np.ndarray,
              saturated: np.ndarray, motion: bool) -> Fault | None:
        """Joint limits, following error (window grows with desired speed), sustained saturation
        and NaN/Inf.  ``motion`` is False while the drives are not enabled (no following error)."""
        if not (np.isfinite(q).all() and np.isfinite(force).all() and np.isfinite(q_d).all()):
            bad = [i + 1 for i in range(self.n)
                   if not (np.isfinite(q[i]) and np.isfinite(force[i]) and np.isfinite(q_d[i]))]
            return Fault("non_finite", f"NaN or Inf in the cycle at drive(s) {bad}",
                         bad[0] if bad else None, {"q": q.tolist(), "force": force.tolist()})
        if self.check_limits:
            if q.min() < self.low or q.max() > self.high:
                i = int(np.argmin(q)) if q.min() < self.low else int(np.argmax(q))
                return Fault("joint_limit", f"drive {i + 1}: position {q[i]:.6f} m outside the soft "
                             f"limits [{self.low}, {self.high}] m", i + 1, {"q_m": float(q[i])})
        if motion:
            np.subtract(q_d, q, out=self._err)
            np.abs(self._err, out=self._err)
            np.abs(qdot_d, out=self._win)
            self._win *= self.cfg.following_error_per_speed_s
            self._win += self.cfg.following_error_m
            if (self._err > self._win).any():
                i = int(np.argmax(self._err - self._win))
                return Fault("following_error", f"drive {i + 1}: following error "
                             f"{self._err[i] * 1e3:.3f} mm exceeds the window {self._win[i] * 1e3:.3f} mm",
                             i + 1, {"error_m": float(self._err[i]), "window_m": float(self._win[i])})
            self.sat_cycles += 1
            self.sat_cycles[~saturated] = 0
            i = int(np.argmax(self.sat_cycles))
            if self.sat_cycles[i] >= self.sat_limit_cycles:
                return Fault("force_saturation", f"drive {i + 1}: force saturated at {force[i]:.1f} N "
                             f"for {self.sat_cycles[i] * self.dt * 1e3:.1f} ms (limit "
                             f"{self.cfg.saturation_time_s * 1e3:.1f} ms)", i + 1,
                             {"force_n": float(force[i])})
        else:
            self.sat_cycles[:] = 0
        return None
