"""Safety checks of the cycle: each limit is a named fault with its cause, drive and values.

``SafetyMonitor.check`` runs once per cycle on preallocated buffers and returns ``None`` or a
:class:`Fault`.  Each kind's reaction (``arrowd.states.FaultKind.reaction``) is chosen by the cycle:
a limit broken by the motion (following error, joint limit, saturation, overruns) leaves the drives
able to decelerate the robot; NaN, a drive fault, an EMCY, a lost heartbeat, missing feedback or an
encoder the other joints contradict does not.

**Encoder consistency.**  Six joints for four degrees of freedom: every pose change moves the joints
along the range of J_m, and the orthogonal projector onto it is eq. 23's R = (J_m^T)^+ J_m^T (the
trajectory's sample carries it).  The joint error e = q - q_d of a robot that lags its reference is
a pose error, e ~ J_m dX, so (I - R) e ~ 0 (second order: about 2 um at 2.7 mm of lag); a reading
that is wrong by b on drive j puts b (I - R) e_j there.  The normalized residual of drive i,
|((I - R) e)_i| / sqrt((I - R)_ii), is largest at j (Cauchy-Schwarz) and equal to |b| sqrt((I -
R)_jj); over ``safety.encoder_residual_m`` the encoder is inconsistent.  ARROW's drives 1 and 3 (and
4 and 5) have collinear columns of I - R: a bias on one is a bias on the other plus a pose change,
so the residual alone cannot tell them apart.  The drive named is the one whose reading, corrected
by the bias that explains the residual (b_i = ((I - R) e)_i / (I - R)_ii), leaves the smallest joint
error ||e - b_i e_i||: the hypothesis under which the robot is where it was commanded, which holds
while the fault is young (detected within a few cycles, before the controller has acted on it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from arrowd.config.daemon import SafetyConfig
from arrowd.control.codes import (
    ENCODER_INCONSISTENT,
    FOLLOWING_ERROR,
    JOINT_LIMIT,
    MIN_REDUNDANCY,
    NON_FINITE,
    OK,
)
from arrowd.control.jit import warmed_kernels
from arrowd.states import FaultKind, FaultReaction

__all__ = ["Fault", "SafetyArrays", "SafetyMonitor", "MIN_REDUNDANCY"]


@dataclass
class Fault:
    kind: FaultKind                       #: a str (a drive event's kind) is taken as its FaultKind
    message: str
    drive: int | None = None              #: 1-based drive number, None when not one drive's
    values: dict = field(default_factory=dict)

    def __post_init__(self):
        self.kind = FaultKind(self.kind)

    @property
    def reaction(self) -> FaultReaction:
        return self.kind.reaction

    def as_dict(self) -> dict:
        return {"kind": str(self.kind), "drive": self.drive, "message": self.message, "values": self.values}


class SafetyArrays(NamedTuple):
    """What :class:`SafetyMonitor` lends the kernels: its limits and its counters (int64 arrays,
    changed in place only)."""

    low: float                       #: joint limits, m
    high: float
    following_error_m: float         #: the following error's window at rest...
    following_error_per_speed_s: float   #: ...and its growth with the desired speed
    sat_limit_cycles: int            #: cycles in a row of saturation that are a fault
    encoder_residual_m: float        #: the encoder-consistency window
    encoder_residual_cycles: int     #: cycles in a row over it that are a fault
    feedback_missing_cycles: int     #: cycles in a row without a TPDO that are a fault
    sat_cycles: np.ndarray
    missing_cycles: np.ndarray
    residual_cycles: np.ndarray


class SafetyMonitor:
    """Per-cycle limits on feedback and commands.

    ``check`` and ``count_feedback`` are numba kernels (``kernels.safety_check``,
    ``kernels.count_feedback``) that return a code and a drive, and that the cycle's steady path
    calls too (:meth:`kernel_arrays` lends the limits and counters); the fault is described here,
    in Python, once a kernel found one (:meth:`describe`).
    """

    def __init__(self, cfg: SafetyConfig, n: int, dt: float, joint_low_m: float, joint_high_m: float):
        self.cfg = cfg
        self.n = n
        self.dt = dt
        self.low = joint_low_m
        self.high = joint_high_m
        self.sat_limit_cycles = max(1, int(round(cfg.saturation_time_s / dt)))
        self._kern = warmed_kernels()
        self._no_R = np.eye(n)
        self.sat_cycles = np.zeros(n, dtype=np.int64)      #: cycles in a row each drive has been saturated
        self.missing_cycles = np.zeros(n, dtype=np.int64)  #: cycles in a row without each drive's TPDO
        self._missing_forecast = np.zeros(n, dtype=np.int64)   # feedback_limit_reached's copy
        #: cycles in a row with a redundancy residual over the window (one counter)
        self.residual_cycles = np.zeros(1, dtype=np.int64)
        self._overrun_ring = [False] * cfg.overrun_window_cycles
        self._overrun_sum = 0
        self._k = 0
        self.check_limits = True        #: joint limits and encoder consistency only mean something once homed

    def kernel_arrays(self) -> SafetyArrays:
        """The limits and counters this monitor lends the kernels (the cycle's steady path)."""
        c = self.cfg
        return SafetyArrays(float(self.low), float(self.high), float(c.following_error_m),
                            float(c.following_error_per_speed_s), self.sat_limit_cycles,
                            float(c.encoder_residual_m), int(c.encoder_residual_cycles),
                            int(c.feedback_missing_cycles), self.sat_cycles, self.missing_cycles,
                            self.residual_cycles)

    def reset(self) -> None:
        self.residual_cycles.fill(0)    # in place: the steady path holds their addresses
        self.sat_cycles.fill(0)
        self.missing_cycles.fill(0)
        self._overrun_ring = [False] * len(self._overrun_ring)
        self._overrun_sum = 0

    def count_feedback(self, fresh: np.ndarray) -> Fault | None:
        """Count cycles without a TPDO per drive; N in a row is a fault."""
        m = self.missing_cycles
        i = self._kern.count_feedback(fresh, m, self.cfg.feedback_missing_cycles)
        return None if i < 0 else self._missing(i, int(m[i]))

    def feedback_limit_reached(self, fresh: np.ndarray) -> bool:
        """Whether :meth:`count_feedback` of ``fresh`` would return the ``feedback_missing``
        fault: the same kernel on a copy of the counters (nothing is counted)."""
        m = self._missing_forecast
        np.copyto(m, self.missing_cycles)
        return self._kern.count_feedback(fresh, m, self.cfg.feedback_missing_cycles) >= 0

    @staticmethod
    def _missing(i: int, cycles: int) -> Fault:
        return Fault(FaultKind.FEEDBACK_MISSING, f"drive {i + 1}: no feedback (TPDO) for "
                     f"{cycles} cycles in a row", i + 1, {"cycles": cycles})

    def count_overrun(self, overran: int, motion: bool = True) -> Fault | None:
        """The ``overruns`` fault when the last ``overrun_window_cycles`` cycles ran past
        ``overrun_limit`` deadlines in all, counting the cycles with ``motion`` (the drives asked
        to be enabled) only.  With the drives disabled nothing moves: an overrun then is neither
        a fault nor held against the next enable (the cycle's caller still counts it for
        ``status``; a stall of the host while the cell idled latched a fault for nothing)."""
        i, counted, total, reached = self._overrun_window(overran, motion)
        self._overrun_sum = total
        self._overrun_ring[i] = counted
        self._k += 1
        if reached:
            return Fault(FaultKind.OVERRUNS, f"{total} cycle overruns within the last "
                         f"{len(self._overrun_ring)} cycles (limit {self.cfg.overrun_limit})",
                         None, {"overruns": total})
        return None

    def overrun_limit_reached(self, overran: int, motion: bool = True) -> bool:
        """Whether :meth:`count_overrun` with these arguments would return the ``overruns`` fault
        (nothing is counted)."""
        return self._overrun_window(overran, motion)[3]

    def _overrun_window(self, overran: int, motion: bool) -> tuple[int, int, int, bool]:
        """The overruns rule, for :meth:`count_overrun` and its forecast: (this cycle's slot in
        the window, its count, the window's overruns once it replaces the oldest cycle's, whether
        that is the limit)."""
        ring = self._overrun_ring
        i = self._k % len(ring)
        counted = int(overran) if motion else 0
        total = self._overrun_sum + counted - int(ring[i])
        return i, counted, total, total >= self.cfg.overrun_limit

    def check(self, q: np.ndarray, q_d: np.ndarray, qdot_d: np.ndarray, force: np.ndarray,
              saturated: np.ndarray, motion: bool, R: np.ndarray | None = None,
              bridged: bool = False) -> Fault | None:
        """NaN/Inf, joint limits, encoder consistency (``R``: the reference's projector of eq. 23;
        once homed; module docstring), following error (window grows with desired speed) and
        sustained saturation, in that order.  ``motion`` is False while the drives are not enabled
        (no following error, no consistency: q_d is q).  ``bridged``: a drive's q is the cycle's
        extrapolation of a TPDO that did not come, not a reading: no consistency test this cycle,
        its count of cycles in a row held (``kernels.safety_check``)."""
        c = self.cfg
        consistency = R is not None and self.check_limits
        code, i = self._kern.safety_check(
            q, q_d, qdot_d, force, saturated, bool(motion), bool(self.check_limits), self.low, self.high,
            c.following_error_m, c.following_error_per_speed_s, self.sat_limit_cycles, self.sat_cycles,
            R if consistency else self._no_R, consistency, bool(bridged), c.encoder_residual_m,
            self.residual_cycles, c.encoder_residual_cycles)
        return None if code == OK else self.describe(code, i, q, q_d, qdot_d, force, R)

    @staticmethod
    def _residuals(q, q_d, R):
        """(normalized residual z, bias b explaining it, e) per drive; 0 where no redundancy (the
        fault's description: the kernel found it)."""
        e = q - q_d
        rho = e - R @ e
        s = 1.0 - np.diagonal(R)
        ok = s > MIN_REDUNDANCY
        s = np.where(ok, s, 1.0)
        z = np.where(ok, np.abs(rho) / np.sqrt(s), 0.0)
        b = np.where(ok, rho / s, 0.0)
        return z, b, e

    def describe(self, code: int, i: int, q, q_d, qdot_d, force, R=None) -> Fault | None:
        """The fault of ``kernels.safety_check``'s (code, 0-based index); None for ``OK``.
        ``R``: the projector the check used."""
        if code == OK:
            return None
        if code == NON_FINITE:
            return self._non_finite(q.tolist(), q_d.tolist(), force.tolist())
        if code == JOINT_LIMIT:
            return self._joint_limit(i, float(q[i]))
        if code == ENCODER_INCONSISTENT:
            return self._encoder_inconsistent(i, q, q_d, R)
        qd, qi = float(q_d[i]), float(q[i])
        if code == FOLLOWING_ERROR:       # the kernel's excess, recomputed with the same operations
            c = self.cfg
            worst = abs(qd - qi) - (c.following_error_m + c.following_error_per_speed_s * abs(float(qdot_d[i])))
            return self._following_error(i, qd, qi, worst)
        return self._saturation(i, float(force[i]), int(self.sat_cycles[i]))

    # ------------------------------------------------------------------ fault descriptions
    def _non_finite(self, qs: list, qds: list, fs: list) -> Fault:
        isfinite = math.isfinite
        bad = [j + 1 for j in range(self.n) if not (isfinite(qs[j]) and isfinite(fs[j]) and isfinite(qds[j]))]
        return Fault(FaultKind.NON_FINITE, f"NaN or Inf in the cycle at drive(s) {bad}", bad[0], {"q": qs, "force": fs})

    def _joint_limit(self, i: int, q_m: float) -> Fault:
        return Fault(FaultKind.JOINT_LIMIT, f"drive {i + 1}: position {q_m:.6f} m outside the soft "
                     f"limits [{self.low}, {self.high}] m", i + 1, {"q_m": q_m})

    def _encoder_inconsistent(self, i: int, q, q_d, R) -> Fault:
        z, b, _ = self._residuals(q, q_d, R)
        zi, bi, w = float(z[i]), float(b[i]), self.cfg.encoder_residual_m
        return Fault(FaultKind.ENCODER_INCONSISTENT, f"drive {i + 1}: position {float(q[i]):.6f} m is not "
                     f"consistent with the other drives' (redundancy residual {zi * 1e3:.3f} mm exceeds "
                     f"the window {w * 1e3:.3f} mm; the reading is off by about {bi * 1e3:.3f} mm)",
                     i + 1, {"residual_m": zi, "window_m": w, "encoder_error_m": bi})

    @staticmethod
    def _following_error(i: int, q_d: float, q: float, worst: float) -> Fault:
        err = abs(q_d - q)
        win = err - worst
        return Fault(FaultKind.FOLLOWING_ERROR, f"drive {i + 1}: following error "
                     f"{err * 1e3:.3f} mm exceeds the window {win * 1e3:.3f} mm",
                     i + 1, {"error_m": err, "window_m": win})

    def _saturation(self, i: int, force_n: float, cycles: int) -> Fault:
        return Fault(FaultKind.FORCE_SATURATION, f"drive {i + 1}: force saturated at {force_n:.1f} N "
                     f"for {cycles * self.dt * 1e3:.1f} ms (limit "
                     f"{self.cfg.saturation_time_s * 1e3:.1f} ms)", i + 1, {"force_n": force_n})
