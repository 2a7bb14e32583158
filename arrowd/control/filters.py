"""Discrete filters of the controllers: C(s) of L1 (eq. 17) and the velocity estimator."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from arrowd.control.jit import warmed_kernels


def lowpass2_coefficients(omega_n: float, zeta: float, dt: float, method: str = "zoh"):
    """(b, a) of the discrete C(z) for C(s) = w^2 / (s^2 + 2 zeta w s + w^2), each (3,), a[0] = 1.

    ``zoh``: exact discretisation for inputs held over the step (the step response equals C(s)'s at
    every sample; b[0] = 0, one sample of delay).  ``tustin``: bilinear, without prewarping.

    ``zoh`` is what ``scipy.signal.cont2discrete`` computes (the exponential of the augmented
    state-space matrix), done here with ``scipy.linalg.expm`` on the controllable canonical form,
    so that the cycle process does not import ``scipy.signal`` (and the interpolate, optimize and
    special packages it pulls in) for this one call.  ``tests/test_control.py`` holds both to
    1e-12.
    """
    if method == "zoh":
        from scipy.linalg import expm  # scipy: heavy, at construction only

        w2 = omega_n ** 2
        M = np.zeros((3, 3))
        M[0, 1] = 1.0
        M[1, 0], M[1, 1] = -w2, -2.0 * zeta * omega_n
        M[1, 2] = 1.0                               # B = (0, 1)
        E = expm(M * dt)
        Phi, Gamma = E[:2, :2], E[:2, 2]
        C = np.array([w2, 0.0])
        # C (zI - Phi)^-1 Gamma = C adj(zI - Phi) Gamma / det(zI - Phi), for a 2 x 2 Phi
        adj0 = np.array([[-Phi[1, 1], Phi[0, 1]], [Phi[1, 0], -Phi[0, 0]]])
        b = np.array([0.0, C @ Gamma, C @ adj0 @ Gamma])
        a = np.array([1.0, -(Phi[0, 0] + Phi[1, 1]), Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0]])
        return b, a
    from scipy.signal import cont2discrete  # heavy (above): only for the tustin method

    num = [omega_n ** 2]
    den = [1.0, 2.0 * zeta * omega_n, omega_n ** 2]
    method = {"zoh": "zoh", "tustin": "bilinear"}[method]
    bd, ad, _ = cont2discrete((num, den), dt, method=method)
    b = np.zeros(3)
    bd = np.ravel(bd)
    b[3 - bd.size:] = bd
    ad = np.asarray(ad, dtype=float)
    return b / ad[0], ad / ad[0]


class Biquad:
    """The coefficients and state of a second-order section per axis in float64, transposed
    direct form II: ``state`` (3, n) holds z1, z2 and y as rows, which the L1 step's kernel
    advances in place (``kernels.l1_step``)."""

    def __init__(self, b, a, n: int):
        self.b0, self.b1, self.b2 = (float(v) for v in b)
        self.a1, self.a2 = float(a[1]), float(a[2])
        self.state = np.zeros((3, n))
        self.z1, self.z2, self.y = self.state

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        """Set the state to the steady state of a constant input ``value``."""
        x = np.broadcast_to(np.asarray(value, dtype=float), self.z1.shape)
        gain = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y = gain * x
        self.z2[:] = self.b2 * x - self.a2 * y
        self.z1[:] = self.b1 * x - self.a1 * y + self.z2
        self.y[:] = y


class VelocityArrays(NamedTuple):
    """What :class:`VelocityEstimator` lends the kernels: its state (the last sample, the estimate,
    started) and its parameters (1 / dt, the low-pass factor)."""

    q_prev: np.ndarray
    v: np.ndarray
    ist: np.ndarray
    inv_dt: float
    alpha: float


class VelocityEstimator:
    """Joint velocity from the quantised positions: backward difference, then a first-order low-pass.

    v_raw[k] = (q[k] - q[k-1]) / dt;  v[k] = v[k-1] + alpha (v_raw[k] - v[k-1]),
    alpha = 1 - exp(-2 pi f_c dt) (exact discretisation of 1 / (1 + s / (2 pi f_c)) for the held
    difference).  A first-order filter was chosen over a biquad: at f_c = 1 kHz it adds only about
    2 deg of phase at the loop's 60 Hz crossover, and it cuts the difference quantum (one encoder
    count per period, 0.5 mm/s at 0.1 um and 5 kHz) by the factor the tracking needs.
    ``cutoff_hz = None`` (or inf) gives the raw difference.

    ``update(q, periods)`` (the kernel ``kernels.velocity_update``) returns an (n,) array owned by
    the estimator (valid until the next update); ``periods`` > 1 when the last sample is that many
    periods old (the cycle overran and the pacer skipped deadlines), so the difference is divided
    by the time that really passed.
    """

    def __init__(self, dt: float, n: int = 6, cutoff_hz: float | None = 1000.0):
        self.dt = float(dt)
        self.n = n
        self.cutoff_hz = cutoff_hz
        if cutoff_hz is None or not math.isfinite(cutoff_hz):
            self.alpha = 1.0
        else:
            self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * self.dt)
        self._q_prev = np.zeros(n)
        self.v = np.zeros(n)
        self._kernel = warmed_kernels().velocity_update
        self._inv_dt = 1.0 / self.dt
        self._ist = np.zeros(1, dtype=np.int64)      # started

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._q_prev[:] = q
        self.v[:] = 0.0 if qdot is None else qdot
        self._ist[0] = 1

    def update(self, q: np.ndarray, periods: int = 1) -> np.ndarray:
        self._kernel(q, self._q_prev, self.v, self._ist,
                     self._inv_dt if periods == 1 else self._inv_dt / periods, self.alpha)
        return self.v

    def kernel_arrays(self) -> VelocityArrays:
        """The state and parameters this estimator lends the kernels (the cycle's joint state)."""
        return VelocityArrays(self._q_prev, self.v, self._ist, self._inv_dt, self.alpha)
