"""Trajectory plans: a desired motion that can be evaluated on any range of its controller samples.

A plan is small (the moves, or the interpolants of a sampled path) whatever the motion's length;
:meth:`CartesianPlan.cartesian` gives (t, X, Xdot, Xddot) of samples ``k0 .. k1 - 1`` and
:func:`joint_block` turns such a range into a :class:`JointTrajectory` with every per-sample term.
Evaluating a range gives exactly the samples of the whole (each sample is computed from its own
time only), so a trajectory prepared in blocks is the trajectory prepared whole.

- :class:`MovesPlan`: quintic point-to-point moves with rests (:func:`cartesian_moves`);
- :class:`SamplesPlan`: a sampled path resampled on the controller grid (:func:`from_samples`);
- :class:`ConcatPlan`: plans one after the other (a planned approach, then a sampled path).

The plans of the daemon's requests (:func:`move_to_plan`, :func:`moves_plan`, :func:`samples_plan`:
the rests the daemon adds) are here too, and the same plans prepared whole (:func:`plan_moves`,
:func:`plan_move_to`, :func:`prepare_moves`, :func:`prepare_samples`) for the tests, the benches and
the cycle's own hold.
"""

from __future__ import annotations

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory.joint import JointTrajectory, joint_trajectory
from arrowd.trajectory.moves import Move, quintic
from arrowd.trajectory.splines import cubic_hermite, quintic_hermite


class CartesianPlan:
    """The interface: ``dt``, ``n_samples``, ``final_pose`` and :meth:`cartesian`."""

    dt: float
    n_samples: int

    def cartesian(self, k0: int, k1: int):
        """(t, X, Xdot, Xddot) of samples ``k0 <= k < k1`` (arrays of k1 - k0 rows)."""
        raise NotImplementedError

    @property
    def duration_s(self) -> float:
        return (self.n_samples - 1) * self.dt

    @property
    def final_pose(self) -> np.ndarray:
        return self.cartesian(self.n_samples - 1, self.n_samples)[1][0]

    def _range(self, k0: int, k1: int) -> tuple[int, int]:
        if not 0 <= k0 <= k1 <= self.n_samples:
            raise IndexError(f"samples {k0}..{k1} outside 0..{self.n_samples}")
        return k0, k1


class MovesPlan(CartesianPlan):
    """Straight moves with a quintic time law (zero velocity and acceleration at both ends), each
    followed by its rest; samples at ``k dt`` from the start of ``rest_before_s``."""

    def __init__(self, start_pose, moves, dt: float, *, rest_before_s: float = 0.5,
                 rest_between_s: float = 0.25, rest_after_s: float = 1.0):
        X0 = np.asarray(start_pose, dtype=float)
        if X0.shape != (4,):
            raise TrajectoryError(f"start pose must have 4 components, got shape {X0.shape}")
        self.dt = float(dt)
        self.start = X0
        segs = []                      # (t_start, duration, from, to)
        tcur = rest_before_s
        cur = X0
        for i, mv in enumerate(moves):
            target = np.asarray(mv.target, dtype=float)
            if target.shape != (4,):
                raise TrajectoryError(f"move {i + 1}: target must have 4 components, got "
                                      f"{target.shape}")
            if not mv.duration_s > 0:
                raise TrajectoryError(f"move {i + 1}: duration must be above 0 s, got "
                                      f"{mv.duration_s}")
            segs.append((tcur, mv.duration_s, cur, target))
            rest = mv.rest_after_s
            if rest is None:
                rest = rest_after_s if i == len(moves) - 1 else rest_between_s
            tcur += mv.duration_s + rest
            cur = target
        self.segments = segs
        total = tcur if moves else rest_before_s
        self.n_samples = int(round(total / dt)) + 1

    def cartesian(self, k0: int, k1: int):
        k0, k1 = self._range(k0, k1)
        n = k1 - k0
        t = self.dt * np.arange(k0, k1)
        X = np.tile(self.start, (n, 1))
        Xd = np.zeros((n, 4))
        Xdd = np.zeros((n, 4))
        segs = self.segments
        first = 0
        if n:
            # the moves over before the range (one after the other in time, so a prefix): only
            # the last of them matters, the range starts at its end (a + 1.0 delta, as below);
            # found by bisection, not by a pass over every move of the trajectory per block
            t0 = t[0]
            lo, hi = 0, len(segs)
            while lo < hi:
                mid = (lo + hi) // 2
                ts, T = segs[mid][0], segs[mid][1]
                if (t0 - ts) / T > 1.0:
                    lo = mid + 1
                else:
                    hi = mid
            first = lo
            if first:
                a, b = segs[first - 1][2], segs[first - 1][3]
                X[:] = a + (b - a)
        for ts, T, a, b in segs[first:]:
            if n and ts > t[-1]:
                break                   # this move and the rest start after the range
            tau = (t - ts) / T
            s, ds, dds = quintic(tau)
            after = t >= ts
            delta = b - a
            X[after] = a + s[after, None] * delta
            inside = after & (tau <= 1.0)
            Xd[inside] = (ds[inside, None] / T) * delta
            Xdd[inside] = (dds[inside, None] / T ** 2) * delta
        return t, X, Xd, Xdd


class SamplesPlan(CartesianPlan):
    """Samples given at times ``t`` resampled onto the grid ``t[0] + k dt``, per pose component: a
    quintic Hermite with X, Xdot and Xddot (exact for quintic moves), a cubic Hermite with X and
    Xdot (both :mod:`arrowd.trajectory.splines`), scipy's not-a-knot cubic spline with X only (a
    library call's case: trajectory files and the daemon's samples always bring Xdot and Xddot);
    derivatives from the interpolant."""

    def __init__(self, t, X, Xdot=None, Xddot=None, dt: float = 2e-4):
        t = np.asarray(t, dtype=float)
        X = np.asarray(X, dtype=float)
        if t.ndim != 1 or t.shape[0] < 2:
            raise TrajectoryError(f"t must be a 1-D array of at least 2 times, got shape {t.shape}")
        if X.shape != (t.shape[0], 4):
            raise TrajectoryError(f"X must have shape ({t.shape[0]}, 4), got {X.shape}")
        steps = np.diff(t)
        if not np.all(steps > 0):
            k = int(np.argmax(~(steps > 0))) + 1
            raise TrajectoryError(f"sample {k}: times must increase strictly (t = {t[k - 1]:.6g}, "
                                  f"{t[k]:.6g} s)")
        if Xdot is not None:
            Xdot = np.asarray(Xdot, dtype=float)
            if Xdot.shape != X.shape:
                raise TrajectoryError(f"Xdot must have shape {X.shape}, got {Xdot.shape}")
        if Xddot is not None:
            if Xdot is None:
                raise TrajectoryError("Xddot needs Xdot")
            Xddot = np.asarray(Xddot, dtype=float)
            if Xddot.shape != X.shape:
                raise TrajectoryError(f"Xddot must have shape {X.shape}, got {Xddot.shape}")
        self.dt = float(dt)
        self.t0 = float(t[0])
        self.n_samples = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
        if Xddot is not None:
            f = quintic_hermite(t, X, Xdot, Xddot)
        elif Xdot is not None:
            f = cubic_hermite(t, X, Xdot)
        else:
            from scipy.interpolate import CubicSpline  # heavy (splines' docstring): this case only

            f = CubicSpline(t, X, axis=0)
        # the derivatives are evaluated from f's own coefficients (``nu``): derivative objects
        # would keep 1.5 times f's coefficients again (a quintic: 5 + 4 per 6) for as long as the
        # plan lives; the values agree to a few 1e-16, the evaluation costs a little more
        self._f = f

    def cartesian(self, k0: int, k1: int):
        k0, k1 = self._range(k0, k1)
        tg = self.t0 + self.dt * np.arange(k0, k1)
        f = self._f
        return tg, f(tg), f(tg, 1), f(tg, 2)


class ConcatPlan(CartesianPlan):
    """``parts`` one after the other on one grid: part i's sample 0 follows part i-1's last sample
    by ``dt``; ``drop_last[i]``: part i's last sample is left out (it equals the next part's
    first)."""

    def __init__(self, parts: list, drop_last: list[bool] | None = None):
        if not parts:
            raise TrajectoryError("no trajectory to join")
        self.dt = parts[0].dt
        self.parts = parts
        drop = drop_last or [False] * len(parts)
        self._counts = [p.n_samples - (1 if d else 0) for p, d in zip(parts, drop)]
        self._first = np.concatenate([[0], np.cumsum(self._counts)]).astype(int)
        self.n_samples = int(self._first[-1])
        # each part's times shifted to follow the previous part's last kept sample by dt
        self._t_first = [p.cartesian(0, 1)[0][0] for p in parts]
        self._offset = []
        t0 = 0.0
        for p, c in zip(parts, self._counts):
            self._offset.append(t0)
            t0 = p.cartesian(c - 1, c)[0][0] - p.cartesian(0, 1)[0][0] + t0 + self.dt

    def cartesian(self, k0: int, k1: int):
        k0, k1 = self._range(k0, k1)
        pieces = []
        for i, p in enumerate(self.parts):
            a, b = int(self._first[i]), int(self._first[i + 1])
            lo, hi = max(k0, a), min(k1, b)
            if lo >= hi:
                continue
            t, X, Xd, Xdd = p.cartesian(lo - a, hi - a)
            pieces.append((t - self._t_first[i] + self._offset[i], X, Xd, Xdd))
        if not pieces:
            return np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4))
        if len(pieces) == 1:
            return pieces[0]
        return tuple(np.concatenate(c) for c in zip(*pieces))


def joint_block(model, plan: CartesianPlan, k0: int, k1: int, *, check: bool = True,
                out: dict | None = None) -> JointTrajectory:
    """Samples ``k0 .. k1 - 1`` of ``plan`` as a :class:`JointTrajectory` (IK, Jacobians, Y_d, R:
    :func:`arrowd.trajectory.joint_trajectory`; ``out``: into these arrays, a ring slot's);
    refusals name the sample by its index in the plan."""
    t, X, Xd, Xdd = plan.cartesian(k0, k1)
    return joint_trajectory(model, t, X, Xd, Xdd, plan.dt, check=check, first_sample=k0, out=out)


def block_ranges(n_samples: int, block_samples: int):
    """(b, k0, k1) of the blocks of a plan: block b holds samples ``b B .. b B + B`` (B + 1 samples:
    one in common with the next block, so a block holds every pair of neighbours it starts)."""
    B = int(block_samples)
    if B < 1:
        raise ValueError(f"block_samples must be at least 1, got {block_samples}")
    b = 0
    while True:
        k0 = b * B
        k1 = min(k0 + B + 1, n_samples)
        yield b, k0, k1
        if k1 >= n_samples:
            return
        b += 1


def n_blocks(n_samples: int, block_samples: int) -> int:
    return max(1, -(-(n_samples - 1) // int(block_samples)))


def cartesian_moves(start_pose, moves, dt: float, *, rest_before_s: float = 0.5,
                    rest_between_s: float = 0.25, rest_after_s: float = 1.0):
    """(t, X, Xdot, Xddot) sampled at ``dt`` for a sequence of moves.

    The motion starts with ``rest_before_s`` at ``start_pose``; each move is followed by its own
    ``rest_after_s``, or by ``rest_between_s`` (``rest_after_s`` for the last move).  Segment
    boundaries need not fall on the grid: each sample is evaluated exactly from the time law.
    """
    plan = MovesPlan(start_pose, moves, dt, rest_before_s=rest_before_s,
                     rest_between_s=rest_between_s, rest_after_s=rest_after_s)
    return plan.cartesian(0, plan.n_samples)


def plan_moves(model, start_pose, moves, dt: float, *, rest_before_s: float = 0.5,
               rest_between_s: float = 0.25, rest_after_s: float = 1.0,
               check: bool = True) -> JointTrajectory:
    """Plan point-to-point moves (see :func:`cartesian_moves`) and convert them to joint space.

    :raises TrajectoryError: a sample breaks a workspace limit (names the sample)
    """
    t, X, Xd, Xdd = cartesian_moves(start_pose, moves, dt, rest_before_s=rest_before_s,
                                    rest_between_s=rest_between_s, rest_after_s=rest_after_s)
    return joint_trajectory(model, t, X, Xd, Xdd, dt, check=check)


def from_samples(model, t, X, Xdot=None, Xddot=None, dt: float = 2e-4, *,
                 check: bool = True) -> JointTrajectory:
    """Resample a Cartesian trajectory given at times ``t`` onto the controller grid and convert it.

    Interpolation, per pose component: with X, Xdot and Xddot a quintic Hermite per interval (exact
    for quintic moves, the knots reproduced exactly); with X and Xdot a cubic Hermite; with X only a
    cubic spline (not-a-knot).  Derivatives come from the interpolant, so they are consistent with
    X.  The grid is t[0] + k dt for k = 0 .. floor((t[-1] - t[0]) / dt).

    :raises TrajectoryError: times not strictly increasing, shapes wrong, or a sample refused by
        :func:`joint_trajectory`
    """
    plan = SamplesPlan(t, X, Xdot, Xddot, dt)
    return joint_block(model, plan, 0, plan.n_samples, check=check)


# ------------------------------------------------------------------ the daemon's plans
def move_to_plan(start, target, duration: float, dt: float):
    """The plan of one move from ``start`` to ``target`` (no rest before, 20 ms after)."""
    return MovesPlan(np.asarray(start, dtype=float), [Move(tuple(map(float, target)), duration)],
                     dt, rest_before_s=0.0, rest_after_s=0.02)


def plan_move_to(model, start, target, duration: float, dt: float) -> JointTrajectory:
    """:func:`move_to_plan` prepared whole."""
    plan = move_to_plan(start, target, duration, dt)
    return joint_block(model, plan, 0, plan.n_samples)


def moves_plan(start, moves: list, dt: float):
    """The plan of ``moves`` from ``start``: no rest before, 0.25 s between, 0.05 s after."""
    return MovesPlan(np.asarray(start, dtype=float), moves, dt, rest_before_s=0.0,
                     rest_between_s=0.25, rest_after_s=0.05)


def samples_plan(samples, dt: float, start=None, approach_s: float | None = None):
    """A sampled trajectory on the controller grid; with ``start`` and ``approach_s`` a planned move
    from ``start`` to the first sample comes first (its last sample, the first sample, left out)."""
    main = SamplesPlan(samples.t, samples.X, samples.Xdot, samples.Xddot, dt)
    if start is None or approach_s is None:
        return main
    first = Move(tuple(map(float, samples.X[0])), approach_s)
    approach = MovesPlan(np.asarray(start, dtype=float), [first], dt, rest_before_s=0.0,
                         rest_between_s=0.0, rest_after_s=0.0)
    return ConcatPlan([approach, main], drop_last=[True, False])


def run_plan(model, given, start, dt: float, *, approach: bool = False):
    """The plan of a ``run`` request's parsed trajectory (:mod:`arrowd.trajectory.parse`) from the
    pose ``start``: its moves (:func:`moves_plan`), or its samples (:func:`samples_plan`), with
    ``approach`` a planned move to the first sample before them (:func:`approach_duration`)."""
    if given.kind == "moves":
        return moves_plan(start, given.to_moves(), dt)
    T = approach_duration(model, start, given.X[0]) if approach else None
    return samples_plan(given, dt, start if approach else None, T)


def prepare_moves(model, start, moves: list, dt: float) -> JointTrajectory:
    """Moves (targets in SI, rest in s) from ``start``, prepared whole (:func:`moves_plan`)."""
    plan = moves_plan(start, moves, dt)
    return joint_block(model, plan, 0, plan.n_samples)


def prepare_samples(model, samples, dt: float, start=None,
                    approach_s: float | None = None) -> JointTrajectory:
    """A sampled trajectory prepared whole (:func:`samples_plan`)."""
    plan = samples_plan(samples, dt, start, approach_s)
    return joint_block(model, plan, 0, plan.n_samples)


def approach_duration(model, start, target, speed_m_s: float = 0.1,
                      minimum_s: float = 0.5) -> float:
    """A gentle duration for a planned approach: the largest joint travel covered at an average
    ``speed_m_s`` (the quintic's peak is 1.875 times its average), at least ``minimum_s``."""
    dq = np.abs(model.inverse_kinematics(np.asarray(target))
                - model.inverse_kinematics(np.asarray(start)))
    return float(max(minimum_s, dq.max() / speed_m_s))
