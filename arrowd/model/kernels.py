"""Compiled (numba) per-sample terms of a desired motion for the rail-and-arm layout, and its
workspace rule: the one implementation of both.

:func:`rail_arms_terms` evaluates, sample by sample, the arm vectors d_i = B_i - A_i, q, J_m and
its time derivative (GEOMETRY's rows [d, d . dRz b] / d_x), qdot, qddot, (J_m^T)^+ =
J_m (J_m^T J_m)^-1 by a 4x4 Cholesky solve, R = (J_m^T)^+ J_m^T (eq. 23), the regressor (eq. 19)
and its parts Y_g, Y_a, and which workspace limit the pose breaks (box, reach, condition of J_m,
rail travel, carriage order and gap: a row of codes per sample, :mod:`arrowd.model.limits`).
:meth:`arrowd.model.rail_arms.RailArmsModel.trajectory_terms` calls it for a trajectory, and
``pose_violations`` and ``first_violation`` for poses; ``tests/oracles/rail_arms.py`` is the numpy
reference the tests hold it to (1e-12, the same refusals).  Imported only when used (numba):
importing the model does not import it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core import config as numba_config

from arrowd.model.limits import (
    BOX_X,
    CARRIAGE_GAP,
    CARRIAGE_ORDER,
    CONDITION,
    OK,
    RAIL_TRAVEL,
    REACH,
)


@njit(nogil=True)          # (compiled into its caller; called alone only by tests)
def symmetric_eigenvalue_range(A, W):
    """(smallest, largest) eigenvalue of the symmetric matrix A by cyclic Jacobi rotations (W: a
    work matrix of A's shape); a 4x4 in a few sweeps, without a LAPACK call per sample."""
    m = A.shape[0]
    for a in range(m):
        for b in range(m):
            W[a, b] = A[a, b]
    for _ in range(50):
        off = 0.0
        scale = 0.0
        for a in range(m):
            scale += W[a, a] * W[a, a]
            for b in range(a + 1, m):
                off += W[a, b] * W[a, b]
        if off <= 1e-32 * scale:
            break
        for p in range(m - 1):
            for q in range(p + 1, m):
                apq = W[p, q]
                if apq == 0.0:
                    continue
                theta = (W[q, q] - W[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(m):
                    wkp = W[k, p]
                    wkq = W[k, q]
                    W[k, p] = c * wkp - s * wkq
                    W[k, q] = s * wkp + c * wkq
                for k in range(m):
                    wpk = W[p, k]
                    wqk = W[q, k]
                    W[p, k] = c * wpk - s * wqk
                    W[q, k] = s * wpk + c * wqk
    lo = W[0, 0]
    hi = W[0, 0]
    for a in range(1, m):
        lo = min(lo, W[a, a])
        hi = max(hi, W[a, a])
    return lo, hi


@njit(nogil=True)          # (compiled into its caller)
def _undefined_dynamic_terms(k, Y, R, Yg, Ya):
    """NaN for sample k's terms that need (J_m^T J_m)^-1: an unreachable or singular pose."""
    Y[k, :, :] = math.nan
    R[k, :, :] = math.nan
    Yg[k, :, :] = math.nan
    Ya[k, :, :] = math.nan


@njit(nogil=True)        # cached where numba's cache directory is when first called: terms_kernel()
def rail_arms_terms(X, Xd, Xdd, rail_y, rail_z, attach, length, branch, S, P, g,
                    box_low, box_high, max_cond, rail_lo, rail_hi, pairs, min_gap,
                    q, qdot, qddot, Jm, Y, R, Yg, Ya, limits):
    """Fill q, qdot, qddot (N, n), Jm, Y, Yg, Ya (N, n, 4), R (N, n, n), and ``limits[k]``, sample
    k's row of codes (:mod:`arrowd.model.limits`: 0 where a limit holds, its code where the pose
    breaks it).  Every limit is evaluated for every sample; ``max_cond`` 0 skips the condition,
    the dearest of them.  A sample that breaks a limit still gets its terms where they are defined;
    an unreachable one (any arm), or one whose J_m^T J_m is not positive definite (a singularity:
    its condition is broken whatever ``max_cond``), gets NaN for the terms it has not.  Returns
    the first sample that breaks a limit, or -1."""
    N = X.shape[0]
    n = attach.shape[0]
    n_pairs = pairs.shape[0]
    cond_slot = 4 + n
    w = np.empty((n, 4))
    wd = np.empty((n, 4))
    Jd = np.empty((n, 4))
    JtJ = np.empty((4, 4))
    L = np.zeros((4, 4))
    pinv = np.empty((n, 4))
    z = np.empty(4)
    work = np.empty((4, 4))
    first = -1
    for k in range(N):
        broken = False
        for slot in range(limits.shape[1]):
            limits[k, slot] = OK
        for j in range(4):
            if not (box_low[j] <= X[k, j] <= box_high[j]):
                limits[k, j] = BOX_X + j
                broken = True
        reachable = True
        th = X[k, 3]
        c = math.cos(th)
        s = math.sin(th)
        thd = Xd[k, 3]
        for i in range(n):
            bx, by, bz = attach[i, 0], attach[i, 1], attach[i, 2]
            rb0 = c * bx - s * by
            rb1 = s * bx + c * by
            drb0 = -s * bx - c * by
            drb1 = c * bx - s * by
            dy = X[k, 1] + rb1 - rail_y[i]
            dz = X[k, 2] + bz - rail_z[i]
            rad = length[i] * length[i] - dy * dy - dz * dz
            if rad <= 0.0:
                limits[k, 4 + i] = REACH
                reachable = False
                continue
            dx = branch[i] * math.sqrt(rad)
            q[k, i] = X[k, 0] + rb0 - dx
            w[i, 0] = dx
            w[i, 1] = dy
            w[i, 2] = dz
            w[i, 3] = dx * drb0 + dy * drb1
            qd = 0.0
            for j in range(4):
                Jm[k, i, j] = w[i, j] / dx
                qd += Jm[k, i, j] * Xd[k, j]
            qdot[k, i] = qd
            dd0 = Xd[k, 0] + drb0 * thd - qd
            dd1 = Xd[k, 1] + drb1 * thd
            dd2 = Xd[k, 2]
            wd[i, 0] = dd0
            wd[i, 1] = dd1
            wd[i, 2] = dd2
            # d . ddRz b with ddRz b = (-rb0, -rb1, 0)
            wd[i, 3] = dd0 * drb0 + dd1 * drb1 + (-dx * rb0 - dy * rb1) * thd
            qdd = 0.0
            for j in range(4):
                Jd[i, j] = wd[i, j] / dx - w[i, j] * (dd0 / (dx * dx))
                qdd += Jm[k, i, j] * Xdd[k, j] + Jd[i, j] * Xd[k, j]
            qddot[k, i] = qdd
        if not reachable:
            q[k, :] = math.nan
            qdot[k, :] = math.nan
            qddot[k, :] = math.nan
            Jm[k, :, :] = math.nan
            _undefined_dynamic_terms(k, Y, R, Yg, Ya)
            if first < 0:
                first = k
            continue
        for a in range(n_pairs):
            gap = q[k, pairs[a, 1]] - q[k, pairs[a, 0]]
            if gap <= 0.0:
                limits[k, 5 + 2 * n + a] = CARRIAGE_ORDER
                broken = True
            elif gap < min_gap:
                limits[k, 5 + 2 * n + a] = CARRIAGE_GAP
                broken = True
        for i in range(n):
            if not (rail_lo <= q[k, i] <= rail_hi):
                limits[k, 5 + n + i] = RAIL_TRAVEL
                broken = True
        # J_m^T J_m, its Cholesky factor and its condition (ratio of singular values of J_m)
        for a in range(4):
            for b in range(4):
                acc = 0.0
                for i in range(n):
                    acc += Jm[k, i, a] * Jm[k, i, b]
                JtJ[a, b] = acc
        positive = True
        for a in range(4):
            for b in range(a + 1):
                acc = JtJ[a, b]
                for m in range(b):
                    acc -= L[a, m] * L[b, m]
                if a == b:
                    if not acc > 0.0:
                        positive = False
                        break
                    L[a, a] = math.sqrt(acc)
                else:
                    L[a, b] = acc / L[b, b]
            if not positive:
                break
        if not positive:
            limits[k, cond_slot] = CONDITION
            _undefined_dynamic_terms(k, Y, R, Yg, Ya)
            if first < 0:
                first = k
            continue
        if max_cond > 0.0:          # (0: the caller checked the workspace already)
            # cond^2 = l_max / l_min <= trace(A) trace(A^-1), A = J_m^T J_m, trace(A^-1) the squared
            # Frobenius norm of L^-1: within the limit by this bound (nearly every pose), the
            # Jacobi rotations are not needed; near it they decide
            trace = JtJ[0, 0] + JtJ[1, 1] + JtJ[2, 2] + JtJ[3, 3]
            inv_trace = 0.0
            for j in range(4):
                for i in range(j, 4):
                    acc = 1.0 if i == j else 0.0
                    for m in range(j, i):
                        acc -= L[i, m] * work[m, j]
                    work[i, j] = acc / L[i, i]
                    inv_trace += work[i, j] * work[i, j]
            if not trace * inv_trace <= max_cond * max_cond:
                lo_ev, hi_ev = symmetric_eigenvalue_range(JtJ, work)
                if not (lo_ev > 0.0 and math.sqrt(hi_ev / lo_ev) <= max_cond):
                    limits[k, cond_slot] = CONDITION
                    broken = True
        if broken and first < 0:
            first = k
        # (J_m^T)^+ = J_m (J_m^T J_m)^-1: row i solves (J_m^T J_m) z = J_m[i]
        for i in range(n):
            for a in range(4):
                acc = Jm[k, i, a]
                for m in range(a):
                    acc -= L[a, m] * z[m]
                z[a] = acc / L[a, a]
            for a in range(3, -1, -1):
                acc = z[a]
                for m in range(a + 1, 4):
                    acc -= L[m, a] * pinv[i, m]
                pinv[i, a] = acc / L[a, a]
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for a in range(4):
                    acc += pinv[i, a] * Jm[k, j, a]
                R[k, i, j] = acc
        for i in range(n):
            y0 = 0.0
            y1 = 0.0
            a0 = 0.0
            a1 = 0.0
            for j in range(n):
                y0 += R[k, i, j] * (S[j] * qddot[k, j])
                y1 += R[k, i, j] * (P[j] * qddot[k, j])
                a0 += R[k, i, j] * (S[j] * qdot[k, j])
                a1 += R[k, i, j] * (P[j] * qdot[k, j])
            Y[k, i, 0] = y0
            Y[k, i, 1] = y1
            Y[k, i, 2] = pinv[i, 0] * Xdd[k, 0] + pinv[i, 1] * Xdd[k, 1] + pinv[i, 2] * (Xdd[k, 2] + g)
            Y[k, i, 3] = pinv[i, 3] * Xdd[k, 3]
            Yg[k, i, 0] = 0.0
            Yg[k, i, 1] = 0.0
            Yg[k, i, 2] = pinv[i, 2] * g
            Yg[k, i, 3] = 0.0
            Ya[k, i, 0] = a0
            Ya[k, i, 1] = a1
            Ya[k, i, 2] = pinv[i, 0] * Xd[k, 0] + pinv[i, 1] * Xd[k, 1] + pinv[i, 2] * Xd[k, 2]
            Ya[k, i, 3] = pinv[i, 3] * Xd[k, 3]
    return first


_cache_dir: object = None       #: numba's cache directory when terms_kernel last set the cache up


def terms_kernel():
    """:func:`rail_arms_terms`, caching its compilations in numba's cache directory as it is now.

    The model calls its kernel when a configuration is checked (its home pose), which is before a
    daemon configures the cache (``loop.numba_cache_dir``, :mod:`arrowd.control.jit`): a kernel
    cached from its import would keep the place it had then.  So the cache is set up here, again
    whenever the directory changed; where numba has nowhere to write (a read-only install before
    its cache is configured) the kernel is compiled in the process."""
    global _cache_dir
    where = numba_config.CACHE_DIR
    if where != _cache_dir:
        _cache_dir = where
        try:
            rail_arms_terms.enable_caching()
        except RuntimeError:        # numba: "no locator available"
            pass
    return rail_arms_terms
