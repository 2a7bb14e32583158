"""Oracle: the C(z) biquad step and the velocity estimator in numpy (``kernels.l1_step``'s C(z)
and ``kernels.velocity_update`` are held to them)."""

from __future__ import annotations

import math

import numpy as np


class BiquadOracle:
    """A second-order section per axis, transposed direct form II, on ``arrowd.control.Biquad``'s
    coefficients: ``step(x)`` filters one sample of the (n,) input and returns the (n,) output (a
    view of an internal buffer, valid until the next step)."""

    def __init__(self, b, a, n: int):
        self.b0, self.b1, self.b2 = (float(v) for v in b)
        self.a1, self.a2 = float(a[1]), float(a[2])
        self.state = np.zeros((3, n))
        self.z1, self.z2, self.y = self.state

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        x = np.broadcast_to(np.asarray(value, dtype=float), self.z1.shape)
        gain = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y = gain * x
        self.z2[:] = self.b2 * x - self.a2 * y
        self.z1[:] = self.b1 * x - self.a1 * y + self.z2
        self.y[:] = y

    def step(self, x: np.ndarray) -> np.ndarray:
        y = self.y
        np.multiply(x, self.b0, out=y)
        y += self.z1
        self.z1[:] = self.b1 * x - self.a1 * y + self.z2
        self.z2[:] = self.b2 * x - self.a2 * y
        return y


class VelocityOracle:
    """``arrowd.control.VelocityEstimator`` in numpy: backward difference over the time that
    passed, first-order low-pass; the first update starts it (velocity 0)."""

    def __init__(self, dt: float, n: int = 6, cutoff_hz: float | None = 1000.0):
        self.dt = float(dt)
        self.n = n
        if cutoff_hz is None or not math.isfinite(cutoff_hz):
            self.alpha = 1.0
        else:
            self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * self.dt)
        self._q_prev = np.zeros(n)
        self._raw = np.zeros(n)
        self.v = np.zeros(n)
        self._started = False

    def reset(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        self._q_prev[:] = q
        self.v[:] = 0.0 if qdot is None else qdot
        self._started = True

    def reenter(self, q: np.ndarray, which: np.ndarray, periods: int = 1) -> None:
        """The joints ``which`` come back at ``q`` after a gap in their readings: their last sample
        moved so that the next update keeps their velocity instead of differentiating the jump."""
        np.copyto(self._q_prev, q - self.v * (self.dt * periods), where=which)

    def update(self, q: np.ndarray, periods: int = 1) -> np.ndarray:
        if not self._started:
            self.reset(q)
            return self.v
        raw = self._raw
        np.subtract(q, self._q_prev, out=raw)
        raw *= 1.0 / (self.dt * periods)
        self._q_prev[:] = q
        raw -= self.v
        raw *= self.alpha
        self.v += raw
        return self.v
