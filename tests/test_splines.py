"""The numpy splines of sampled paths against scipy's interpolants of the same data."""

import subprocess
import sys

import numpy as np
import pytest
from scipy.interpolate import BPoly, CubicHermiteSpline, make_interp_spline

from arrowd.trajectory.splines import (
    PiecewisePolynomial,
    cubic_hermite,
    quintic_hermite,
    quintic_spline_derivatives,
)


def _data(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.03, n))
    y = np.cumsum(rng.normal(scale=0.01, size=(n, 4)), axis=0)
    return t, y, rng.normal(size=(n, 4)), rng.normal(size=(n, 4))


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("n", [2, 3, 50])
def test_quintic_hermite_is_scipys_bpoly(n):
    t, y, yd, ydd = _data(n)
    ref = BPoly.from_derivatives(t, np.stack([y, yd, ydd], axis=1))
    f = quintic_hermite(t, y, yd, ydd)
    x = np.linspace(t[0] - 0.005, t[-1] + 0.005, 997)        # the ends extend, as scipy's do
    for nu in range(4):
        assert _rel(f(x, nu), ref(x, nu)) < 1e-12, nu
    # it interpolates what it was given, to rounding
    for nu, v in enumerate((y, yd, ydd)):
        assert np.max(np.abs(f(t, nu) - v)) < 1e-11 * max(1.0, np.max(np.abs(v)))


def test_cubic_hermite_is_scipys():
    t, y, yd, _ = _data(40, seed=1)
    ref = CubicHermiteSpline(t, y, yd, axis=0)
    f = cubic_hermite(t, y, yd)
    x = np.linspace(t[0], t[-1], 1001)
    for nu in range(3):
        assert _rel(f(x, nu), ref(x, nu)) < 1e-12, nu


@pytest.mark.parametrize("n", [2, 3, 4, 7, 400])
def test_quintic_spline_derivatives_are_make_interp_splines(n):
    t, y, _, _ = _data(n, seed=2)
    zero = np.zeros(4)
    ref = make_interp_spline(t, y, k=5, bc_type=([(1, zero), (2, zero)], [(1, zero), (2, zero)]), axis=0)
    m, a = quintic_spline_derivatives(t, y)
    assert m.shape == a.shape == y.shape
    scale_m = max(np.max(np.abs(ref.derivative(1)(t))), 1.0)
    scale_a = max(np.max(np.abs(ref.derivative(2)(t))), 1.0)
    assert np.max(np.abs(m - ref.derivative(1)(t))) < 1e-11 * scale_m
    assert np.max(np.abs(a - ref.derivative(2)(t))) < 1e-11 * scale_a
    assert np.all(m[[0, -1]] == 0.0) and np.all(a[[0, -1]] == 0.0)


def test_quintic_spline_is_four_times_continuous():
    """The quintic Hermite on those derivatives: the 3rd and 4th derivatives of neighbouring
    pieces meet at every inner knot (what the system imposes), where a cubic Hermite's do not."""
    t, y, _, _ = _data(30, seed=3)
    m, a = quintic_spline_derivatives(t, y)
    f = quintic_hermite(t, y, m, a)
    c = f.c
    h = np.diff(t)[:, None]
    for nu in (3, 4):
        # the left piece's nu-th derivative at its right end, the right piece's at its left end
        left = sum(c[j, :-1] * h[:-1] ** (j - nu) * np.prod(np.arange(j - nu + 1, j + 1)) for j in range(nu, 6))
        right = c[nu, 1:] * np.prod(np.arange(1, nu + 1))
        assert np.max(np.abs(left - right)) < 1e-7 * np.max(np.abs(right)), nu


def test_derivatives_are_the_values_finite_differences():
    t, y, yd, ydd = _data(20, seed=4)
    f = quintic_hermite(t, y, yd, ydd)
    x = np.linspace(t[1], t[-2], 50) + 1e-4      # off the knots
    e = 1e-6
    for nu in range(3):
        fd = (f(x + e, nu) - f(x - e, nu)) / (2 * e)
        assert _rel(fd, f(x, nu + 1)) < 1e-6, nu


def test_evaluation_shapes_and_bad_pieces():
    t, y, yd, ydd = _data(5)
    f = quintic_hermite(t, y, yd, ydd)
    assert f(np.zeros((3, 2)) + t[1]).shape == (3, 2, 4)
    assert f(t[2]).shape == (4,)
    with pytest.raises(ValueError, match="pieces"):
        PiecewisePolynomial(np.zeros((6, 3)), np.arange(5.0))


def test_the_supervisors_preparation_does_not_import_scipy_interpolate():
    """A sampled file's whole path (CSV with velocities and accelerations, read, planned, every
    block prepared) without scipy.interpolate: it cost the supervisor some 23 MB."""
    code = (
        "import sys, numpy as np\n"
        "from arrowd.config import load_config\n"
        "from arrowd.config import load_model\n"
        "from arrowd.trajectory.plan import SamplesPlan, joint_block\n"
        "from arrowd.trajectory import parse\n"
        "model = load_model(load_config('config/sim.yaml'))\n"
        "t = np.linspace(0, 1, 51); X = np.tile(model.home_pose, (51, 1)); X[:, 0] += 0.01 * t ** 3\n"
        "V = np.zeros_like(X); V[:, 0] = 0.03 * t ** 2; A = np.zeros_like(X); A[:, 0] = 0.06 * t\n"
        "plan = SamplesPlan(t, X, V, A, 2e-4)\n"
        "joint_block(model, plan, 0, plan.n_samples)\n"
        "parse.spline_derivatives(t, X)\n"
        "bad = [m for m in sys.modules if m.startswith('scipy.interpolate')]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n")
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("make", ["quintic", "cubic"])
def test_pieces_made_per_evaluation_are_the_whole_coefficients_bit_for_bit(make):
    """A Hermite keeps its knots and makes the coefficients of the pieces an evaluation needs:
    every value, derivative and block of it equals the polynomial on all its coefficients bit for
    bit, inside, on the knots and beyond both ends."""
    t, y, yd, ydd = _data(300, seed=6)
    f = quintic_hermite(t, y, yd, ydd) if make == "quintic" else cubic_hermite(t, y, yd)
    whole = PiecewisePolynomial(f.c, t)
    assert f.c.shape == (6 if make == "quintic" else 4, 299, 4)
    x = np.concatenate([np.linspace(t[0] - 0.01, t[-1] + 0.01, 4001), t])
    for nu in range(4):
        np.testing.assert_array_equal(f(x, nu), whole(x, nu))
        for a, b in ((0, 1), (10, 400), (3999, 4001), (4001, 4301)):       # blocks, one piece to many
            np.testing.assert_array_equal(f(x[a:b], nu), whole(x[a:b], nu))
    assert f(np.zeros(0)).shape == (0, 4)
