"""Piecewise polynomials through sampled paths, in numpy alone.

A sampled trajectory is resampled onto the controller grid through one of these (plain power-basis
pieces, evaluated by Horner's rule on the interval each time falls in).  They stand in for scipy's
``BPoly.from_derivatives``, ``CubicHermiteSpline`` and ``make_interp_spline(k=5)``, which give the
same polynomials: importing ``scipy.interpolate`` (with the optimize, special and sparse packages
it pulls in) costs the supervisor more memory than the whole trajectory it prepares.

- :func:`quintic_hermite`: values, first and second derivatives at every knot;
- :func:`cubic_hermite`: values and first derivatives;
- :func:`quintic_spline_derivatives`: the first and second derivatives at the knots of the C4
  quintic spline through values alone, at rest at both ends (a banded solve, scipy.linalg's).

Both Hermites are a :class:`HermitePieces`, which keeps the knots and makes the coefficients of the
pieces each evaluation needs; :class:`PiecewisePolynomial` is the same evaluation on all
coefficients at once (``HermitePieces.c``), the form the tests hold it to bit for bit.
"""

from __future__ import annotations

import numpy as np


class PiecewisePolynomial:
    """``c[j, i]`` is the coefficient of ``(x - x[i]) ** j`` on ``[x[i], x[i + 1]]``; the end
    pieces extend beyond the knots.  Values may be vectors (trailing axes of ``c``).

    :param c: (k + 1, m, ...) coefficients, lowest order first
    :param x: (m + 1,) increasing knots
    """

    def __init__(self, c: np.ndarray, x: np.ndarray):
        self.c = np.asarray(c, dtype=float)
        self.x = np.asarray(x, dtype=float)
        if self.c.ndim < 2 or self.c.shape[1] != self.x.shape[0] - 1:
            raise ValueError(f"{self.c.shape[1:2]} pieces for {self.x.shape[0]} knots")

    @property
    def order(self) -> int:
        return self.c.shape[0] - 1

    def __call__(self, x: np.ndarray, nu: int = 0) -> np.ndarray:
        """The ``nu``-th derivative at ``x`` (any shape): shape ``x.shape + c.shape[2:]``."""
        x = np.asarray(x, dtype=float)
        flat = x.ravel()
        i = _piece_of(self.x, flat)
        return _horner(self.c, i, flat - self.x[i], nu).reshape(x.shape + self.c.shape[2:])


def _piece_of(knots: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The piece each of ``x`` falls in (the end pieces extend beyond the knots)."""
    return np.clip(np.searchsorted(knots, x, side="right") - 1, 0, knots.shape[0] - 2)


def _horner(c: np.ndarray, i: np.ndarray, s: np.ndarray, nu: int) -> np.ndarray:
    """The ``nu``-th derivative of pieces ``c[:, i]`` at offsets ``s`` from their knots."""
    s = s.reshape((-1,) + (1,) * (c.ndim - 2))
    k = c.shape[0] - 1
    out = np.zeros((s.shape[0],) + c.shape[2:])
    for j in range(k, nu - 1, -1):             # Horner on the nu-th derivative's coefficients
        f = 1.0
        for p in range(j - nu + 1, j + 1):
            f *= p
        out *= s
        out += f * c[j, i]
    return out


class HermitePieces:
    """A piecewise Hermite polynomial kept as its knot data, its coefficients made for the pieces an
    evaluation needs (the values are those of :class:`PiecewisePolynomial` on all coefficients, bit
    for bit: each piece's coefficients are the same arithmetic on its two knots).  A trajectory
    evaluated block by block then holds its samples and no coefficients: a quintic's are 6 values
    per piece and component where its knots hold 3.

    :param coefficients: ``coefficients(lo, hi)``: the (k + 1, hi - lo, ...) coefficients of pieces
        ``lo .. hi - 1``
    """

    def __init__(self, x: np.ndarray, coefficients):
        self.x = x
        self._coefficients = coefficients

    @property
    def c(self) -> np.ndarray:
        """All the coefficients (made on each access)."""
        return self._coefficients(0, self.x.shape[0] - 1)

    def __call__(self, x: np.ndarray, nu: int = 0) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        flat = x.ravel()
        i = _piece_of(self.x, flat)
        if flat.shape[0] == 0:
            c = self._coefficients(0, 1)
            return np.zeros(x.shape + c.shape[2:])
        lo, hi = int(i.min()), int(i.max()) + 1
        c = self._coefficients(lo, hi)
        return _horner(c, i - lo, flat - self.x[i], nu).reshape(x.shape + c.shape[2:])


def _steps(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.diff(t).reshape((-1,) + (1,) * (np.ndim(y) - 1))


def quintic_hermite(t, y, yd, ydd) -> HermitePieces:
    """The piecewise quintic through values ``y``, first ``yd`` and second derivatives ``ydd`` at
    the knots ``t`` ((N, ...) arrays): on each interval of length h, with D = y1 - y0,
    c3 = (20 D - (12 yd0 + 8 yd1) h - (3 ydd0 - ydd1) h^2) / 2h^3, and likewise c4, c5."""
    t, y, yd, ydd = (np.asarray(a, dtype=float) for a in (t, y, yd, ydd))
    _check_knots(t, y)

    def coefficients(lo: int, hi: int) -> np.ndarray:
        h = _steps(t[lo:hi + 1], y)
        d = y[lo + 1:hi + 1] - y[lo:hi]
        m0, m1, a0, a1 = yd[lo:hi], yd[lo + 1:hi + 1], ydd[lo:hi], ydd[lo + 1:hi + 1]
        h2 = h * h
        c = np.empty((6,) + d.shape)
        c[0] = y[lo:hi]
        c[1] = m0
        c[2] = 0.5 * a0
        c[3] = (20.0 * d - (12.0 * m0 + 8.0 * m1) * h - (3.0 * a0 - a1) * h2) / (2.0 * h2 * h)
        c[4] = ((-30.0 * d + (16.0 * m0 + 14.0 * m1) * h + (3.0 * a0 - 2.0 * a1) * h2)
                / (2.0 * h2 * h2))
        c[5] = (12.0 * d - 6.0 * (m0 + m1) * h - (a0 - a1) * h2) / (2.0 * h2 * h2 * h)
        return c

    return HermitePieces(t, coefficients)


def cubic_hermite(t, y, yd) -> HermitePieces:
    """The piecewise cubic through values ``y`` and first derivatives ``yd`` at the knots ``t``."""
    t, y, yd = (np.asarray(a, dtype=float) for a in (t, y, yd))
    _check_knots(t, y)

    def coefficients(lo: int, hi: int) -> np.ndarray:
        h = _steps(t[lo:hi + 1], y)
        slope = (y[lo + 1:hi + 1] - y[lo:hi]) / h
        m0, m1 = yd[lo:hi], yd[lo + 1:hi + 1]
        c = np.empty((4,) + slope.shape)
        c[0] = y[lo:hi]
        c[1] = m0
        c[2] = (3.0 * slope - 2.0 * m0 - m1) / h
        c[3] = (m0 + m1 - 2.0 * slope) / (h * h)
        return c

    return HermitePieces(t, coefficients)


def _check_knots(t: np.ndarray, y: np.ndarray) -> None:
    if t.ndim != 1 or t.shape[0] < 2 or y.shape[0] != t.shape[0]:
        raise ValueError(f"{y.shape[0]} values for {t.shape[0]} knots (at least 2, one per knot)")


def quintic_spline_derivatives(t, y) -> tuple[np.ndarray, np.ndarray]:
    """(y', y'') at the knots of the quintic spline through ``y`` ((N, ...)) at the knots ``t``
    that is four times continuously differentiable and has y' = y'' = 0 at both ends (the spline
    ``make_interp_spline(t, y, k=5, bc_type=([(1, 0), (2, 0)], [(1, 0), (2, 0)]))`` is).

    Unknowns (m_i, a_i) = (y'(t_i), y''(t_i)) of the quintic Hermite pieces; at every inner knot
    the third and fourth derivatives of the two pieces meet: a banded system (3 sub- and
    super-diagonals), solved by scipy.linalg's ``solve_banded``."""
    from scipy.linalg import solve_banded  # heavy: only samples without derivatives need it

    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = t.shape[0]
    tail = y.shape[1:]
    if n < 3:                                     # no inner knot: both ends at rest is all
        return np.zeros(y.shape), np.zeros(y.shape)
    h = np.diff(t)
    d = (y[1:] - y[:-1]).reshape(n - 1, -1)
    # band storage: ab[3 + r - c, c] = A[r, c]; rows 2i (3rd derivative), 2i + 1 (4th) of knot i,
    # unknowns m_i at column 2i, a_i at 2i + 1; the ends are identity rows (y' = y'' = 0)
    ab = np.zeros((7, 2 * n))
    ab[3, [0, 1, 2 * n - 2, 2 * n - 1]] = 1.0
    hl, hr = h[:-1], h[1:]                      # the intervals left and right of knots 1 .. n - 2
    col = 2 * np.arange(1, n - 1)               # m_i's column, also the 3rd derivative's row
    # (row offset: 0 the 3rd derivative, 1 the 4th; column offset from m_i:
    # -2 m_{i-1} .. +3 a_{i+1})
    terms = {
        (0, -2): -24 / hl ** 2, (0, -1): -3 / hl, (0, 0): 36 / hr ** 2 - 36 / hl ** 2,
        (0, 1): 9 / hl + 9 / hr, (0, 2): 24 / hr ** 2, (0, 3): -3 / hr,
        (1, -2): -168 / hl ** 3, (1, -1): -24 / hl ** 2, (1, 0): -192 / hl ** 3 - 192 / hr ** 3,
        (1, 1): 36 / hl ** 2 - 36 / hr ** 2, (1, 2): -168 / hr ** 3, (1, 3): 24 / hr ** 2,
    }
    # scaled by the mean step h0 (unknowns m h0 and a h0^2, rows times h0^3 and h0^4): every
    # coefficient of order one, the solution to some 1e-13 of scipy's B-spline instead of 1e-11
    h0 = float(np.mean(h))
    for (ro, co), v in terms.items():
        ab[3 + ro - co, col + co] = v * h0 ** (3 + ro) / h0 ** (1 + (co & 1))
    b = np.zeros((2 * n, d.shape[1]))
    b[col] = (60 * d[1:] / hr[:, None] ** 3 - 60 * d[:-1] / hl[:, None] ** 3) * h0 ** 3
    b[col + 1] = (-360 * d[:-1] / hl[:, None] ** 4 - 360 * d[1:] / hr[:, None] ** 4) * h0 ** 4
    x = solve_banded((3, 3), ab, b).reshape((2 * n,) + tail)
    x[[0, 1, -2, -1]] = 0.0                  # the ends' rows: exactly at rest (no pivots' rounding)
    return x[0::2] / h0, x[1::2] / (h0 * h0)
